"""
The settings every algorithm shares, as dataclasses whose defaults are the paper's (``train/agents/*.yaml``
document them and override them through :func:`sb3_worldmodel.agents.registry.load_config`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from sb3_worldmodel.agents.controller import SQUASHES
from sb3_worldmodel.envs.actions import check_action_map
from sb3_worldmodel.envs.shaping import SKIPPED_TILE_CHARGES
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.seeds import SELECTION
from sb3_worldmodel.settings import NonNegative, Positive, Probability, validate

LR_SCHEDULES = ("constant", "linear")
SELECTION_SEEDS = SELECTION.stop - SELECTION.start
"""How many seeds model selection has (:data:`sb3_worldmodel.seeds.SELECTION`): checks and final selection
together play no more tracks."""


@dataclass
class AgentConfig:
    """Settings every algorithm shares."""

    eval_every: Positive[int] = 20_000
    """Model selection every this many timesteps (CMA-ES: generations)."""
    eval_episodes: Positive[int] = 10
    """Episodes of each model-selection evaluation (fixed seeds 900_000, ...; the paper: 10 test rollouts)."""
    max_episode_steps: Positive[int] | None = None
    """Cut training and selection episodes after this many steps (None: CarRacing's 1000). For tests."""
    fast_env: bool = True
    """Run the fast pixel-identical CarRacing-v3 (False: gymnasium's own, `--stock-env`)."""
    no_progress_patience: Positive[int] | None = None
    """Training episodes only: end one after this many consecutive negative-reward steps (None: never)."""
    skipped_tile_penalty: NonNegative[float] = 0.0
    """Training episodes only: subtract this per tile left behind unvisited (a lap with a skipped tile never ends in
    CarRacing; 0: off), at the episode's end (SB3 algorithms: as ``skipped_tile_charge`` says). Dream training
    ignores it."""

    def __post_init__(self) -> None:
        validate(self, f"{type(self).__name__}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class SB3AgentConfig(AgentConfig):
    """Settings the SB3 algorithms share."""

    timesteps: Positive[int] = 250_000
    """Total env steps over all envs."""
    n_envs: Positive[int] = 16
    """Parallel envs (the paper: 16 agents in 16 environments)."""
    vec_env: str = "subproc"
    """VecEnv class of the raw-frame envs: "subproc" (one process each) or "dummy" (in-process)."""
    eval_workers: NonNegative[int] = 0
    """Worker processes of the model-selection evaluations (0: in the training process)."""
    final_selection_episodes: NonNegative[int] = 0
    """At the end of training, the ``final_selection_top`` best checks each play this many more selection episodes
    (the seeds after the checks'), and the one with the best mean over all its selection episodes becomes
    best_model.zip (0: none; the best check wins, the paper's selection). Their frames count in env_frames."""
    final_selection_top: Positive[int] = 3
    """How many of the best checks (by their selection mean) the final selection replays; their models wait in
    ``candidates/`` until then."""
    learning_rate: Positive[float] = 1e-4
    """Adam learning rate of actor and critic (the paper: 0.0001)."""
    lr_schedule: str = "constant"
    """"constant", or "linear": from learning_rate down to 0 at the last timestep."""
    normalize_reward: bool = False
    """Train on rewards scaled by a running estimate of the return's std (VecNormalize)."""
    normalize_obs: bool = False
    """Scale each [z, h] feature by its running mean and std (VecNormalize, clipped at 10); the statistics are saved
    with each model file (``obs_stats.npz``, ``best_obs_stats.npz``) and applied wherever the agent acts. Not for
    pixels."""
    no_progress_penalty: NonNegative[float] = 0.0
    """Training episodes only: subtracted from the reward of the step at which no_progress_patience ends one."""
    skipped_tile_charge: str = "end"
    """When skipped_tile_penalty is charged: "end" (at the episode's end, as for CMA-ES) or "skip" (at the step that
    leaves each tile behind, paid back if the car visits it later: the same sum over an episode that drives
    forward, where a learner from single steps sees it; ``envs.shaping.SkippedTilePenalty``)."""
    action_repeat: Positive[int] = 1
    """Env steps per decision: each action is applied this many times and the rewards summed, in training,
    selection and evaluation alike (the world model still reads every frame). Timesteps count decisions;
    ``env_frames`` in agent.json counts frames."""
    deterministic: bool = True
    """Act with the policy's mean action (SB3's ``deterministic=True``). false: the agent acts by sampling from its
    policy, seeded per episode, in model selection, the final selection and by default in ``evaluate`` and
    ``play``, so that the sampling is chosen on the selection seeds, not the evaluation seeds. Training always
    samples."""
    action_map: str = "env"
    """The agent's action space: "env" (CarRacing's own box; a squashed policy, as SAC's, TQC's and DDPG's, rescales
    to it and so brakes at 0.5 at its centre), "clip_brake" ([-1, 1]^3 with gas = (a + 1) / 2 and
    brake = clip(a, 0, 1), World Models' mapping: no brake at the centre) or "no_brake" ([-1, 1]^2: steer, and
    gas = (a + 1) / 2; never a brake). Part of the agent: training, selection and evaluation alike."""
    gamma: Probability = 0.99
    """Discount (not given in the paper; SB3's default)."""
    features_dim: Positive[int] = 512
    """Output of the features extractor: Linear(288 -> 512) or the CNN -> 512, then ReLU."""
    pi_arch: list[Positive[int]] = field(default_factory=lambda: [256, 256])
    """Actor hidden layers."""
    image_size: Positive[int] = 64
    """Pixel baselines: side of the grayscale frames."""
    frame_stack: Positive[int] = 2
    """Pixel baselines: stacked frames."""
    fused_adam: bool = True
    """Adam as torch's fused kernel (``fused=True``: one pass over each parameter instead of one per operation),
    the same update up to float rounding; at the paper's minibatches of 5 a gradient step costs about half. false:
    torch's default Adam, as runs before this setting trained."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.vec_env not in ("subproc", "dummy"):
            raise UserError(f"config vec_env: {self.vec_env!r} is not one of 'subproc', 'dummy'")
        check_action_map(self.action_map)
        if self.eval_episodes + self.final_selection_episodes > SELECTION_SEEDS:
            raise UserError(
                f"config eval_episodes + final_selection_episodes: "
                f"{self.eval_episodes + self.final_selection_episodes} is more than the {SELECTION_SEEDS:,} "
                "selection seeds"
            )
        if self.skipped_tile_charge not in SKIPPED_TILE_CHARGES:
            raise UserError(
                f"config skipped_tile_charge: {self.skipped_tile_charge!r} is not one of "
                f"{', '.join(map(repr, SKIPPED_TILE_CHARGES))}"
            )
        if self.lr_schedule not in LR_SCHEDULES:
            raise UserError(
                f"config lr_schedule: {self.lr_schedule!r} is not one of {', '.join(map(repr, LR_SCHEDULES))}"
            )


@dataclass
class CMAESConfig(AgentConfig):
    """CMA-ES on the linear controller a = W [z, h] + b."""

    eval_every: Positive[int] = 10
    """Model selection every this many generations."""
    generations: Positive[int] = 250
    """Generations to run (the paper's Fig. 4: 250)."""
    popsize: Positive[int] = 16
    """Candidates per generation (the paper: 16; Ha & Schmidhuber: 64)."""
    trials: Positive[int] = 1
    """Episodes per candidate; fitness = their mean return (Ha & Schmidhuber: 16)."""
    sigma0: Positive[float] = 0.1
    """Initial CMA-ES step size."""
    workers: NonNegative[int] | None = None
    """Worker processes evaluating candidates (None: one per CPU core, at most popsize x trials; 0: in-process)."""
    squash: str = "clip_brake"
    """Actions from the controller's outputs: "clip_brake" (World Models': brake = clip(tanh, 0, 1)) or "affine"
    (brake = (tanh + 1) / 2, braking at 0.5 at W = 0); measured in docs/results.md."""
    batch_episodes: Positive[int] = 8
    """Episodes a worker plays in lock-step, with one batched world-model call per step (1: one at a time).
    Results depend on it (float rounding), never on ``workers``; more batches than workers keep cores busy."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.squash not in SQUASHES:
            raise UserError(f"squash: {self.squash!r} is not one of {', '.join(SQUASHES)}")
