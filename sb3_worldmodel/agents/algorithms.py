"""
The SB3 algorithms on [z, h] and pixels, one entry each: its config (the paper's settings as defaults, SB3's
parameter names where they exist) and how the SB3 model is built from it. Adding an SB3 algorithm is one entry here.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_worldmodel.agents.configs import SB3AgentConfig
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.settings import NonNegative, Positive, Probability

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.utils import LinearSchedule

    from sb3_worldmodel.agents.policies import StepDecaySchedule

# SB3, torch and the networks are imported where a model is built (the functions below), so that the algorithms'
# names, titles and configs (the registry, ``sb3-wm train --help``) import none of them.


@dataclass
class PPOConfig(SB3AgentConfig):
    """PPO with the paper's settings (SB3 parameter names where they exist)."""

    timesteps: Positive[int] = 250_000
    """Total env steps (the paper trains PPO for 250 episodes of 1000 steps)."""
    n_steps: Positive[int] = 20
    """Steps per env between updates (the paper: an update every 20 time-steps)."""
    batch_size: Positive[int] = 5
    """Minibatch size (the paper: 5; SB3 needs > 1 and n_steps x n_envs a multiple of it)."""
    n_epochs: Positive[int] = 4
    """Epochs per update."""
    gae_lambda: Probability = 0.95
    """GAE lambda (not given in the paper; SB3's default)."""
    ent_coef: NonNegative[float] = 0.005
    """Entropy bonus weight (the paper: 0.005)."""
    vf_coef: NonNegative[float] = 0.5
    """Value loss weight (SB3's default)."""
    max_grad_norm: Positive[float] = 0.5
    """Gradient clipping (SB3's default)."""
    clip_range: Positive[float] = 0.1
    """Initial clip ratio (the paper: 0.1)."""
    clip_range_min: NonNegative[float] = 0.01
    """Floor of the clip ratio (the paper: 0.01)."""
    clip_range_decay: Probability = 0.995
    """Clip-ratio factor per update (the paper: 0.995)."""
    vf_arch: list[Positive[int]] = field(default_factory=lambda: [1024, 1024])
    """Critic hidden layers."""
    share_features_extractor: bool = False
    """One features layer for actor and critic (False: each has its own, like the paper's two networks)."""
    log_std_init: float = 0.0
    """Initial log sigma (SB3's sigma is a learnt parameter, not an output of the actor: see ppo.yaml)."""
    use_sde: bool = False
    """Generalised state-dependent exploration (gSDE) instead of independent Gaussian noise."""
    sde_sample_freq: int = -1
    """With gSDE: resample the exploration matrix every this many steps (-1: once per rollout)."""
    squash_output: bool = False
    """With gSDE: squash actions with tanh and rescale them to the action box (SB3's squash_output), so that the
    mean action stays inside it; False: clip what falls outside, where the mean can drift far out (docs/results.md).
    Pair it with ``action_map: clip_brake``, whose box is [-1, 1]^3, so that tanh's centre is no brake."""
    target_kl: Positive[float] | None = None
    """Stop an update's epochs at the first minibatch whose approximate KL divergence from the rollout's policy
    passes 1.5 x this (SB3's target_kl; None: always all n_epochs)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.batch_size < 2:
            raise UserError(f"config batch_size: PPO needs at least 2 (advantage normalisation), got {self.batch_size}")
        if self.squash_output and not self.use_sde:
            raise UserError("config squash_output: needs use_sde: true (SB3 squashes only gSDE's actions)")


@dataclass
class DDPGConfig(SB3AgentConfig):
    """DDPG with the paper's settings (SB3 parameter names where they exist)."""

    timesteps: Positive[int] = 500_000
    """Total env steps (the paper trains DDPG for 500 episodes of 1000 steps)."""
    buffer_size: Positive[int] = 100_000
    """Replay buffer size (the paper: 100,000)."""
    batch_size: Positive[int] = 32
    """Minibatch per gradient step (the paper: 32)."""
    learning_starts: NonNegative[int] = 1_000
    """Random-action steps before learning starts (not in the paper)."""
    tau: Probability = 0.005
    """Target networks' soft-update rate (SB3's default; not in the paper)."""
    train_freq: Positive[int] = 1
    """Update every this many steps of every env."""
    gradient_steps: int = -1
    """Gradient steps per update; -1: one per transition collected (each of the paper's 16 agents updates)."""
    n_steps: Positive[int] = 1
    """Steps of each n-step return the critic learns from (SB3's ``n_steps``, its ``NStepReplayBuffer``); 1: none."""
    qf_arch: list[Positive[int]] = field(default_factory=lambda: [1024, 1024])
    """Critic hidden layers after [features, action embedding]."""
    action_embed_dim: Positive[int] = 512
    """The critic's action layer (the paper: 512)."""
    stochastic_actor: bool = True
    """Act with mu + eps sigma (the paper); False: the stock DDPG actor mu."""
    noise_scale: NonNegative[float] = 1.0
    """Initial scale of the Brownian (Ornstein-Uhlenbeck) exploration noise (the paper: 1.0)."""
    noise_scale_min: NonNegative[float] = 0.1
    """Floor of the noise scale (the paper: 0.1)."""
    noise_decay: Probability = 0.99
    """Noise-scale factor per episode (the paper: 0.99)."""
    noise_sigma: NonNegative[float] = 0.2
    """OU sigma at scale 1 (not in the paper; the DDPG paper's 0.2)."""
    noise_theta: NonNegative[float] = 0.15
    """OU mean reversion (the DDPG paper's 0.15)."""
    noise_dt: Positive[float] = 1.0
    """OU time step (1: one env step)."""
    save_replay_buffer: bool = False
    """Save the replay buffer with each checkpoint so a resumed run keeps it (large: ~230 MB world model)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_gradient_steps(self.gradient_steps)


def _check_gradient_steps(gradient_steps: int) -> None:
    if gradient_steps == 0 or gradient_steps < -1:
        raise UserError(f"gradient_steps must be >= 1, or -1 (one per transition), got {gradient_steps}")


def _replay_kwargs(config: DDPGConfig | MaxEntropyConfig) -> dict[str, Any]:
    """The constructor arguments every off-policy algorithm (DDPG, SAC, TQC, CrossQ) takes from its config."""
    return {
        "learning_rate": learning_rate(config),
        "buffer_size": config.buffer_size,
        "learning_starts": config.learning_starts,
        "batch_size": config.batch_size,
        "gamma": config.gamma,
        "train_freq": config.train_freq,
        "gradient_steps": config.gradient_steps,
        "n_steps": config.n_steps,
    }


def _shared_policy_kwargs(config: SB3AgentConfig, pixels: bool, adam_eps: float) -> dict[str, Any]:
    # adam_eps: SB3's own choice per policy (1e-5 for PPO's, torch's 1e-8 for the off-policy ones), which SB3 only
    # fills in when no optimizer_kwargs are given
    from torch import nn

    from sb3_worldmodel.agents.pixels import PixelEncoderCNN
    from sb3_worldmodel.agents.policies import WorldModelExtractor

    optimizer_kwargs: dict[str, Any] = {"eps": adam_eps}
    if config.fused_adam:
        optimizer_kwargs["fused"] = True
    return {
        "activation_fn": nn.ReLU,  # the paper's hidden layers are ReLU (SB3's PPO default is tanh)
        "features_extractor_class": PixelEncoderCNN if pixels else WorldModelExtractor,
        "features_extractor_kwargs": {"features_dim": config.features_dim},
        "optimizer_kwargs": optimizer_kwargs,
    }


def learning_rate(config: SB3AgentConfig) -> float | LinearSchedule:
    """SB3's learning_rate argument: the number, or a schedule from it down to 0 (``lr_schedule: linear``)."""
    if config.lr_schedule == "linear":
        from stable_baselines3.common.utils import LinearSchedule

        return LinearSchedule(config.learning_rate, 0.0, 1.0)
    return config.learning_rate


def clip_schedule(config: PPOConfig, n_envs: int) -> StepDecaySchedule:
    """The paper's clip range 0.1 -> 0.01, x0.995 per update, as an SB3 schedule."""
    from sb3_worldmodel.agents.policies import StepDecaySchedule

    return StepDecaySchedule(
        config.clip_range, config.clip_range_min, config.clip_range_decay, config.timesteps, config.n_steps * n_envs
    )


def ppo_kwargs(config: PPOConfig, env: Any, pixels: bool) -> dict[str, Any]:
    """PPO's constructor arguments with the paper's networks and hyperparameters."""
    rollout = config.n_steps * config.n_envs
    if rollout % config.batch_size:
        raise UserError(f"ppo config: n_steps x n_envs = {rollout} is not a multiple of batch_size {config.batch_size}")
    policy_kwargs = _shared_policy_kwargs(config, pixels, adam_eps=1e-5)
    policy_kwargs.update(
        net_arch={"pi": list(config.pi_arch), "vf": list(config.vf_arch)},
        share_features_extractor=config.share_features_extractor,
        log_std_init=config.log_std_init,
        squash_output=config.squash_output,
    )
    return {
        "policy": "CnnPolicy" if pixels else "MlpPolicy",
        "learning_rate": learning_rate(config),
        "n_steps": config.n_steps,
        "batch_size": config.batch_size,
        "n_epochs": config.n_epochs,
        "gamma": config.gamma,
        "gae_lambda": config.gae_lambda,
        "clip_range": clip_schedule(config, config.n_envs),
        "ent_coef": config.ent_coef,
        "vf_coef": config.vf_coef,
        "max_grad_norm": config.max_grad_norm,
        "use_sde": config.use_sde,
        "sde_sample_freq": config.sde_sample_freq,
        "target_kl": config.target_kl,
        "policy_kwargs": policy_kwargs,
    }


def ppo_resumed(model: Any, config: PPOConfig) -> None:
    # The decay schedule maps SB3's progress onto updates through the total timesteps of this run.
    model.clip_range = clip_schedule(config, model.n_envs)


def ddpg_kwargs(config: DDPGConfig, env: Any, pixels: bool) -> dict[str, Any]:
    """DDPG's constructor arguments with the paper's networks, noise and hyperparameters."""
    from sb3_worldmodel.agents.policies import DecayingOUNoise, PaperDDPGPolicy

    action_dim = int(np.prod(env.action_space.shape))
    noise = DecayingOUNoise(
        np.zeros(action_dim),
        np.full(action_dim, config.noise_sigma),
        theta=config.noise_theta,
        dt=config.noise_dt,
        scale=config.noise_scale,
        decay=config.noise_decay,
        min_scale=config.noise_scale_min,
    )
    policy_kwargs = _shared_policy_kwargs(config, pixels, adam_eps=1e-8)
    policy_kwargs.update(
        net_arch={"pi": list(config.pi_arch), "qf": list(config.qf_arch)},
        action_embed_dim=config.action_embed_dim,
        stochastic_actor=config.stochastic_actor,
        n_critics=1,  # what stable_baselines3.DDPG sets itself; written here so that loading can rebuild it
    )
    return {
        "policy": PaperDDPGPolicy,
        **_replay_kwargs(config),
        "tau": config.tau,
        "action_noise": noise,
        "policy_kwargs": policy_kwargs,
    }


@dataclass
class MaxEntropyConfig(SB3AgentConfig):
    """What SAC, TQC and CrossQ share (not in the paper): SB3's defaults, with the paper's 512 features layer in
    front of the heads."""

    timesteps: Positive[int] = 500_000
    """Total env steps (DDPG's budget in the paper)."""
    learning_rate: Positive[float] = 3e-4
    """Adam learning rate of actor, critics and entropy coefficient (SB3's default)."""
    buffer_size: Positive[int] = 300_000
    """Replay buffer size (300,000 [z, h] transitions are ~0.7 GB)."""
    batch_size: Positive[int] = 256
    """Minibatch per gradient step (SB3's default)."""
    learning_starts: NonNegative[int] = 5_000
    """Random-action steps before learning starts."""
    train_freq: Positive[int] = 1
    """Update every this many steps of every env."""
    gradient_steps: int = 1
    """Gradient steps per update; -1: one per transition collected."""
    n_steps: Positive[int] = 1
    """Steps (decisions) of each n-step return the critics learn from (SB3's ``n_steps``, its
    ``NStepReplayBuffer``: rewards summed over up to n steps, cut at an episode's end); 1: one-step returns."""
    ent_coef: str = "auto"
    """Entropy coefficient: "auto" (learnt, SB3's default), "auto_0.1" (learnt from 0.1) or a number."""
    target_entropy: float | None = None
    """With a learnt ``ent_coef``: the policy entropy it steers to; None: SB3's "auto", minus the action dims (-3)."""
    qf_arch: list[Positive[int]] = field(default_factory=lambda: [256, 256])
    """Critic hidden layers after the features layer."""
    use_sde: bool = False
    """Generalised state-dependent exploration (gSDE) instead of independent Gaussian noise."""
    sde_sample_freq: int = -1
    """With gSDE: resample the exploration matrix every this many steps (-1: once per rollout)."""
    save_replay_buffer: bool = False
    """Save the replay buffer with each checkpoint so a resumed run keeps it (large: ~0.7 GB at 300,000 [z, h])."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_gradient_steps(self.gradient_steps)
        if not self.ent_coef.startswith("auto"):
            try:
                float(self.ent_coef)
            except ValueError:
                raise UserError(f"ent_coef must be 'auto', 'auto_X' or a number, got {self.ent_coef!r}") from None
            if self.target_entropy is not None:
                raise UserError(f"target_entropy: needs a learnt ent_coef ('auto' or 'auto_X'), got {self.ent_coef!r}")


@dataclass
class OffPolicyConfig(MaxEntropyConfig):
    """SAC: the shared settings and the target critics' update rate."""

    tau: Probability = 0.005
    """Target networks' soft-update rate."""


@dataclass
class TQCConfig(OffPolicyConfig):
    """TQC (sb3-contrib): SAC with distributional critics whose top quantiles are dropped."""

    n_quantiles: Positive[int] = 25
    """Quantiles per critic (sb3-contrib's default)."""
    n_critics: Positive[int] = 2
    """Critics."""
    top_quantiles_to_drop_per_net: NonNegative[int] = 2
    """Quantiles dropped per critic to curb overestimation."""


@dataclass
class CrossQConfig(MaxEntropyConfig):
    """CrossQ (sb3-contrib): SAC without target critics, whose actor and critics normalise their layers' inputs
    (batch renormalisation), the critic's batch joining the current and the next transitions."""

    learning_rate: Positive[float] = 1e-3
    """Adam learning rate of actor, critics and entropy coefficient (sb3-contrib's CrossQ default)."""
    qf_arch: list[Positive[int]] = field(default_factory=lambda: [1024, 1024])
    """Critic hidden layers after the features layer (sb3-contrib's default; CrossQ's authors found wide critics
    better, at a cost per gradient step)."""
    policy_delay: Positive[int] = 3
    """Update the actor (and the entropy coefficient) once every this many critic updates."""
    batch_norm_momentum: Probability = 0.01
    """Rate at which the normalisation's running statistics follow each batch's."""
    renorm_warmup_steps: NonNegative[int] = 100_000
    """Gradient steps over which batch renormalisation's correction limits open up from plain batch norm."""
    adam_beta1: Probability = 0.5
    """Adam's first-moment decay (CrossQ's authors': 0.5; torch's default 0.9)."""


def _max_entropy_kwargs(config: MaxEntropyConfig, pixels: bool) -> dict[str, Any]:
    """The constructor arguments SAC, TQC and CrossQ take alike: the 512 features layer, then SB3's heads."""
    policy_kwargs = _shared_policy_kwargs(config, pixels, adam_eps=1e-8)
    policy_kwargs["net_arch"] = {"pi": list(config.pi_arch), "qf": list(config.qf_arch)}
    ent_coef: str | float = config.ent_coef if config.ent_coef.startswith("auto") else float(config.ent_coef)
    return {
        "policy": "CnnPolicy" if pixels else "MlpPolicy",
        **_replay_kwargs(config),
        "ent_coef": ent_coef,
        "target_entropy": "auto" if config.target_entropy is None else config.target_entropy,
        "use_sde": config.use_sde,
        "sde_sample_freq": config.sde_sample_freq,
        "policy_kwargs": policy_kwargs,
    }


def off_policy_kwargs(config: OffPolicyConfig, env: Any, pixels: bool) -> dict[str, Any]:
    """SAC's (and TQC's) constructor arguments."""
    kwargs = {**_max_entropy_kwargs(config, pixels), "tau": config.tau}
    if isinstance(config, TQCConfig):
        kwargs["policy_kwargs"].update(n_quantiles=config.n_quantiles, n_critics=config.n_critics)
        kwargs["top_quantiles_to_drop_per_net"] = config.top_quantiles_to_drop_per_net
    return kwargs


def crossq_kwargs(config: CrossQConfig, env: Any, pixels: bool) -> dict[str, Any]:
    """CrossQ's constructor arguments. Its one policy class takes the CNN as its features extractor on pixels."""
    kwargs = {**_max_entropy_kwargs(config, pixels), "policy": "MlpPolicy", "policy_delay": config.policy_delay}
    kwargs["policy_kwargs"]["optimizer_kwargs"]["betas"] = (config.adam_beta1, 0.999)
    kwargs["policy_kwargs"].update(
        batch_norm_momentum=config.batch_norm_momentum, renorm_warmup_steps=config.renorm_warmup_steps
    )
    return kwargs


@dataclass(frozen=True)
class SB3Algorithm:
    """An SB3 algorithm as ``sb3-wm train`` runs it."""

    name: str
    """Command-line name: ``sb3-wm train NAME``."""
    title: str
    """Name in tables and figures."""
    sb3_class_path: str
    """Where the SB3 (or sb3-contrib) class is, ``module:name``: :attr:`sb3_class` imports it."""
    config_class: type[SB3AgentConfig]
    """Its settings."""
    make_kwargs: Callable[[Any, Any, bool], dict[str, Any]]
    """(config, training VecEnv, pixels) -> the constructor's arguments, ``policy`` included."""
    resumed: Callable[[Any, Any], None] | None = None
    """Called on a model loaded to resume training, with the run's config."""

    @property
    def sb3_class(self) -> type[BaseAlgorithm]:
        """The SB3 (or sb3-contrib) class (imported here, at first use: see :attr:`sb3_class_path`)."""
        module, name = self.sb3_class_path.split(":")
        return getattr(importlib.import_module(module), name)


SB3_ALGORITHMS: dict[str, SB3Algorithm] = {
    algo.name: algo
    for algo in (
        SB3Algorithm("ppo", "PPO", "stable_baselines3:PPO", PPOConfig, ppo_kwargs, ppo_resumed),
        SB3Algorithm("ddpg", "DDPG", "stable_baselines3:DDPG", DDPGConfig, ddpg_kwargs),
        SB3Algorithm("sac", "SAC", "stable_baselines3:SAC", OffPolicyConfig, off_policy_kwargs),
        SB3Algorithm("tqc", "TQC", "sb3_contrib:TQC", TQCConfig, off_policy_kwargs),
        SB3Algorithm("crossq", "CrossQ", "sb3_contrib:CrossQ", CrossQConfig, crossq_kwargs),
    )
}
