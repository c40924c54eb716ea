"""
Dreams: environments backed by the MDN-RNN alone (Ha & Schmidhuber's "training inside the dream").

A dream starts from a real first frame, encoded by the VAE, with h = 0. Each step advances
h_{t+1} = LSTM(z_t, a_t, h_t) exactly as :class:`~sb3_worldmodel.wrappers.WorldModelObsWrapper` does, then samples
z_{t+1} from the mixture the MDN head predicts from h_{t+1}; the reward head gives the reward, the done head
termination, and episodes are cut after ``max_episode_steps`` (CarRacing's 1000). Observations are the wrapper's
[z, h], so an agent trained in a dream runs unchanged on the real wrapped env.

Temperature (World Models): the mixture logits are divided by T and renormalised, the sigmas multiplied by sqrt(T).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.vec_env import VecEnv

from sb3_worldmodel.data.rollouts import CorruptRolloutError, Rollout, open_rollout_dirs
from sb3_worldmodel.dream_config import (
    DREAM_MAX_STEPS,
    VIDEO_FPS,
    VIDEO_SEED,
    VIDEO_STEPS,
    VIDEO_TEMPERATURE,
    DreamConfig,
)
from sb3_worldmodel.envs.factory import make_raw_env
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.models.mdrnn import LSTMState, MDRNNOutput
from sb3_worldmodel.models.vae import frames_to_tensor
from sb3_worldmodel.models.world_model import WorldModel
from sb3_worldmodel.wrappers import load_world_model, world_model_observation_space

START_SEEDS = (2_000_000, 2**31)
"""Seeds of fresh real resets drawn by dreams: the training seed range (agents.folder), never an evaluation track."""


Starts = Sequence[str | os.PathLike] | np.ndarray | None
"""Where dreams start: rollout folders (their first frames), raw uint8 frames (N, 96, 96, 3), or None (fresh resets)."""


def _paths(starts: Starts) -> list[str] | None:
    if isinstance(starts, (str, os.PathLike)):
        starts = [starts]
    return None if starts is None or isinstance(starts, np.ndarray) else [str(s) for s in starts]


def _raw_or(starts: Starts, paths: list[str] | None) -> Starts:
    return starts if isinstance(starts, np.ndarray) else paths


def carracing_action_space(action_dim: int) -> gym.spaces.Box:
    """CarRacing-v3's Box: steer in [-1, 1], gas and brake in [0, 1] (other sizes: [-1, 1])."""
    if action_dim == 3:
        return gym.spaces.Box(np.array([-1.0, 0.0, 0.0], np.float32), np.array([1.0, 1.0, 1.0], np.float32))
    return gym.spaces.Box(-1.0, 1.0, (action_dim,), np.float32)


def sample_mixture(
    output: MDRNNOutput, temperature: float, uniform: torch.Tensor, normal: torch.Tensor
) -> torch.Tensor:
    """
    z_{t+1} drawn from the MDN's mixture at ``temperature``, from given noise (so that callers choose its streams).

    :param output: the MDN head's prediction, batch (B, ...)
    :param uniform: (B,) in [0, 1): picks the component by inverse CDF of the tempered weights
    :param normal: (B, Z) standard normal: z = mu_k + sigma_k sqrt(T) normal
    """
    weights = torch.softmax(output.log_pi / temperature, dim=-1)
    cdf = weights.cumsum(dim=-1)
    k = (cdf < uniform.unsqueeze(-1)).sum(dim=-1).clamp_(max=weights.shape[-1] - 1)
    index = k.view(-1, 1, 1).expand(-1, 1, output.mus.shape[-1])
    mu = output.mus.gather(1, index).squeeze(1)
    sigma = output.sigmas.gather(1, index).squeeze(1)
    return mu + sigma * math.sqrt(temperature) * normal


class Dreamer:
    """
    The batched dream step shared by the dream envs and the CMA-ES dream runner.

    :param world_model: a loaded world model
    :param config: temperature and done threshold
    """

    def __init__(self, world_model: WorldModel, config: DreamConfig) -> None:
        self.world_model = world_model
        self.config = config
        self.action_space = carracing_action_space(world_model.config.action_dim)

    @torch.no_grad()
    def step(
        self, z: torch.Tensor, actions: np.ndarray, state: LSTMState, uniform: torch.Tensor, normal: torch.Tensor
    ) -> tuple[torch.Tensor, LSTMState, np.ndarray, np.ndarray]:
        """
        :return: z_{t+1}, (h_{t+1}, c_{t+1}), rewards (B,) float32, terminated (B,) bool
        """
        actions = np.clip(np.asarray(actions, dtype=np.float32), self.action_space.low, self.action_space.high)
        state = self.world_model.step(z, actions, state)
        output = self.world_model.mdrnn.predict(state)
        z_next = sample_mixture(output, self.config.temperature, uniform, normal)
        rewards = output.reward.float().cpu().numpy()
        terminated = (torch.sigmoid(output.done_logit) > self.config.done_threshold).cpu().numpy()
        return z_next, state, rewards, terminated

    def noise(self, batch: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """The (uniform, normal) noise of one step of ``batch`` dreams."""
        device = self.world_model.device
        uniform = torch.rand(batch, generator=generator, device=device)
        normal = torch.randn(batch, self.world_model.config.z_size, generator=generator, device=device)
        return uniform, normal


class DreamStarts:
    """
    Real first frames that dreams start from, as latents (the VAE's mean).

    :param world_model: the world model whose VAE encodes them
    :param rollouts: rollout folders (their first frames), raw env frames (N, 96, 96, 3) uint8, or None: a fresh
        real reset of CarRacing per dream
    :param fast_env: fresh resets use the fast pixel-identical CarRacing
    """

    def __init__(self, world_model: WorldModel, rollouts: Starts = None, fast_env: bool = True) -> None:
        self.world_model = world_model
        self.fast_env = fast_env
        self.real_frames = 0
        """Real env frames used (fresh resets)."""
        self._env: gym.Env | None = None
        self._pool: torch.Tensor | None = None
        if isinstance(rollouts, np.ndarray):
            self._pool = world_model.encode(rollouts)
        elif rollouts is not None:
            self._pool = self._encode_rollout_starts(_paths(rollouts))

    def _encode_rollout_starts(self, rollouts: Sequence[str | os.PathLike]) -> torch.Tensor:
        refs, preprocessing = open_rollout_dirs(list(rollouts))
        if preprocessing != self.world_model.config.preprocessing:
            raise UserError(
                f"dream starts {', '.join(map(str, rollouts))}: preprocessing {preprocessing} differs from the "
                f"world model's {self.world_model.config.preprocessing}"
            )
        frames = []
        for ref in refs:
            try:
                frames.append(Rollout.load(ref.path).frames[0])
            except CorruptRolloutError:
                continue
        if not frames:
            raise UserError(f"dream starts {', '.join(map(str, rollouts))}: no readable rollout")
        with torch.no_grad():
            mu, _ = self.world_model.vae.encode(frames_to_tensor(np.stack(frames), self.world_model.device))
        return mu

    @property
    def size(self) -> int | None:
        """Recorded first frames to choose from (None: fresh real resets)."""
        return None if self._pool is None else len(self._pool)

    def sample(self, rng: np.random.Generator, n: int) -> torch.Tensor:
        """``n`` starting latents (n, Z), chosen with ``rng``."""
        if self._pool is not None:
            return self._pool[torch.as_tensor(rng.integers(len(self._pool), size=n), device=self._pool.device)]
        if self._env is None:
            self._env = make_raw_env(self.fast_env)
        frames = [self._env.reset(seed=int(rng.integers(*START_SEEDS)))[0] for _ in range(n)]
        self.real_frames += n
        return self.world_model.encode(np.stack(frames))

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None


def _frame(world_model: WorldModel, z: torch.Tensor) -> np.ndarray:
    with torch.no_grad():
        image = world_model.vae.decode(z)
    return (image.permute(0, 2, 3, 1).clamp(0, 1) * 255).round().byte().cpu().numpy()


class WorldModelDreamEnv(gym.Env):
    """
    A Gymnasium env backed by the MDN-RNN: observations [z, h] in exactly :class:`WorldModelObsWrapper`'s format.

    ``reset`` starts from a real first frame (from recorded rollouts, or a fresh real reset) with h = 0; ``step(a)``
    advances the LSTM, samples z' from the MDN at ``temperature``, takes the reward from the reward head and
    termination from the done head; episodes are truncated after ``max_episode_steps``. ``render`` decodes z
    through the VAE decoder (64x64 frames).

    :param ckpt: world-model checkpoint or a loaded :class:`WorldModel`
    :param temperature: MDN temperature
    :param starts: rollout folders whose first frames start the dreams, raw env frames, or None: fresh real resets
    :param max_episode_steps: time limit
    :param done_threshold: terminate when the done head's probability exceeds it
    :param device: torch device of the world model
    :param render_mode: None or "rgb_array"
    :param fast_env: fresh resets use the fast pixel-identical CarRacing
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        ckpt: str | os.PathLike | WorldModel,
        temperature: float = 1.0,
        starts: Starts = None,
        max_episode_steps: int = DREAM_MAX_STEPS,
        done_threshold: float = 0.5,
        device: torch.device | str = "cpu",
        render_mode: str | None = None,
        fast_env: bool = True,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise UserError(f"WorldModelDreamEnv: render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = DreamConfig(temperature, _paths(starts), done_threshold, max_episode_steps)
        self.world_model = load_world_model(ckpt, device)
        self.dreamer = Dreamer(self.world_model, self.config)
        self.starts = DreamStarts(self.world_model, _raw_or(starts, self.config.starts), fast_env)
        self.observation_space = world_model_observation_space(self.world_model)
        self.action_space = self.dreamer.action_space
        self.render_mode = render_mode
        self._generator = torch.Generator(device=self.world_model.device)
        self._generator_seeded = False
        self._z: torch.Tensor | None = None
        self._state = self.world_model.initial_state(1)
        self._steps = 0

    @property
    def real_frames(self) -> int:
        """Real env frames used so far (fresh resets)."""
        return self.starts.real_frames

    def _observation(self) -> np.ndarray:
        return torch.cat([self._z[0], self._state[0][0]]).cpu().numpy().astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._generator.manual_seed(seed)
        elif not self._generator_seeded:
            self._generator.manual_seed(int(self.np_random.integers(2**63)))
        self._generator_seeded = True
        self._state = self.world_model.initial_state(1)
        self._z = self.starts.sample(self.np_random, 1)
        self._steps = 0
        return self._observation(), {}

    def step(self, action):
        if self._z is None:
            raise gym.error.ResetNeeded("WorldModelDreamEnv: call reset before step")
        uniform, normal = self.dreamer.noise(1, self._generator)
        self._z, self._state, rewards, terminated = self.dreamer.step(
            self._z, np.asarray(action, dtype=np.float32).reshape(1, -1), self._state, uniform, normal
        )
        self._steps += 1
        done = bool(terminated[0])
        truncated = not done and self._steps >= self.config.max_episode_steps
        return self._observation(), float(rewards[0]), done, truncated, {}

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array" or self._z is None:
            return None
        return _frame(self.world_model, self._z)[0]

    def close(self) -> None:
        self.starts.close()


class WorldModelDreamVecEnv(VecEnv):
    """
    ``num_envs`` dreams stepped in one batched forward pass: an SB3 VecEnv with :class:`WorldModelDreamEnv`'s
    observations, rewards and episode ends. Done dreams restart at once (SB3's convention): their last observation
    is ``infos[i]["terminal_observation"]``, and ``infos[i]["TimeLimit.truncated"]`` marks a time-limit cut.
    With ``num_envs=1`` and the same seed, it dreams exactly the single env's first episode.

    :param ckpt: world-model checkpoint or a loaded :class:`WorldModel`
    :param num_envs: dreams stepped together
    :param temperature, starts, max_episode_steps, done_threshold, device, render_mode, fast_env: as
        :class:`WorldModelDreamEnv`
    :param seed: seed of the start choice and the MDN sampling (also settable by ``seed()`` before ``reset``)
    """

    def __init__(
        self,
        ckpt: str | os.PathLike | WorldModel,
        num_envs: int,
        temperature: float = 1.0,
        starts: Starts = None,
        max_episode_steps: int = DREAM_MAX_STEPS,
        done_threshold: float = 0.5,
        device: torch.device | str = "cpu",
        render_mode: str | None = None,
        fast_env: bool = True,
        seed: int | None = None,
    ) -> None:
        if num_envs < 1:
            raise UserError(f"WorldModelDreamVecEnv: num_envs must be >= 1, got {num_envs}")
        self.config = DreamConfig(temperature, _paths(starts), done_threshold, max_episode_steps)
        self.world_model = load_world_model(ckpt, device)
        self.dreamer = Dreamer(self.world_model, self.config)
        self.starts = DreamStarts(self.world_model, _raw_or(starts, self.config.starts), fast_env)
        self.render_mode = render_mode
        super().__init__(num_envs, world_model_observation_space(self.world_model), self.dreamer.action_space)
        self._rng = np.random.default_rng(seed)
        self._generator = torch.Generator(device=self.world_model.device)
        self._generator.manual_seed(int(self._rng.integers(2**63)) if seed is None else seed)
        self._state = self.world_model.initial_state(num_envs)
        self._z: torch.Tensor | None = None
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._actions: np.ndarray | None = None

    @property
    def real_frames(self) -> int:
        """Real env frames used so far (fresh resets)."""
        return self.starts.real_frames

    def _observations(self, z: torch.Tensor, hidden: torch.Tensor) -> np.ndarray:
        return torch.cat([z, hidden], dim=1).cpu().numpy().astype(np.float32)

    def reset(self) -> np.ndarray:
        seed = self._seeds[0]
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._generator.manual_seed(seed)
        self._reset_seeds()
        self._reset_options()
        self._state = self.world_model.initial_state(self.num_envs)
        self._z = self.starts.sample(self._rng, self.num_envs)
        self._steps[:] = 0
        return self._observations(self._z, self._state[0])

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, -1)

    def step_wait(self):
        uniform, normal = self.dreamer.noise(self.num_envs, self._generator)
        z, (h, c), rewards, terminated = self.dreamer.step(self._z, self._actions, self._state, uniform, normal)
        self._steps += 1
        truncated = ~terminated & (self._steps >= self.config.max_episode_steps)
        dones = terminated | truncated
        observations = self._observations(z, h)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        done_envs = np.flatnonzero(dones)
        if len(done_envs):
            for i in done_envs:
                infos[i]["terminal_observation"] = observations[i].copy()
                infos[i]["TimeLimit.truncated"] = bool(truncated[i])
            index = torch.as_tensor(done_envs, device=h.device)
            h, c = h.index_fill(0, index, 0.0), c.index_fill(0, index, 0.0)
            z = z.index_copy(0, index, self.starts.sample(self._rng, len(done_envs)))
            observations[done_envs] = self._observations(z[index], h[index])
            self._steps[done_envs] = 0
        self._z, self._state = z, (h, c)
        return observations, rewards.astype(np.float32), dones, infos

    def get_images(self) -> Sequence[np.ndarray | None]:
        if self.render_mode != "rgb_array" or self._z is None:
            return [None] * self.num_envs
        return list(_frame(self.world_model, self._z))

    def close(self) -> None:
        self.starts.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        raise AttributeError(f"WorldModelDreamVecEnv: its dreams have no method {method_name!r}")

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


@torch.no_grad()
def head_metrics(
    ckpt: str | os.PathLike | WorldModel, rollouts: Sequence[str | os.PathLike], done_threshold: float = 0.5
) -> dict[str, Any]:
    """
    How well the MDN-RNN predicts reward and done on recorded rollouts, teacher-forced: the LSTM reads the real
    latents (the VAE's mean) and actions, and every step's reward and done predictions are compared with the real
    ones.

    :param rollouts: rollout folders (held out from the world model's training data, for an honest figure)
    :return: steps, reward mean absolute error and RMSE, the RMSE of always predicting the mean real reward, the
        correlation of predicted and real rewards, the same error on the steps that crossed a tile (reward > 0),
        and done positives, predicted positives, precision and recall at ``done_threshold``
    """
    world_model = load_world_model(ckpt)
    refs, preprocessing = open_rollout_dirs(list(rollouts))
    if preprocessing != world_model.config.preprocessing:
        raise UserError(f"rollouts: preprocessing {preprocessing} differs from the world model's")
    predicted, real, done_prob, done = [], [], [], []
    for ref in refs:
        rollout = Rollout.load(ref.path)
        mu, _ = world_model.vae.encode(frames_to_tensor(rollout.frames, world_model.device))
        actions = torch.as_tensor(rollout.actions, dtype=torch.float32, device=world_model.device)
        output, _ = world_model.mdrnn(mu[None, :-1], actions[None])
        predicted.append(output.reward[0].cpu().numpy())
        done_prob.append(torch.sigmoid(output.done_logit[0]).cpu().numpy())
        real.append(rollout.rewards)
        done.append(rollout.terminated)
    predicted, real = np.concatenate(predicted).astype(np.float64), np.concatenate(real).astype(np.float64)
    fired, done = np.concatenate(done_prob) > done_threshold, np.concatenate(done)
    tiles = real > 0
    true_positives = int((fired & done).sum())
    return {
        "rollouts": len(refs),
        "steps": len(real),
        "real_reward_mean": float(real.mean()),
        "predicted_reward_mean": float(predicted.mean()),
        "reward_mae": float(np.abs(predicted - real).mean()),
        "reward_rmse": float(np.sqrt(((predicted - real) ** 2).mean())),
        "reward_rmse_of_the_mean": float(real.std()),
        "reward_correlation": float(np.corrcoef(predicted, real)[0, 1]) if real.std() and predicted.std() else None,
        "tile_steps": int(tiles.sum()),
        "reward_mae_on_tile_steps": float(np.abs(predicted - real)[tiles].mean()) if tiles.any() else None,
        "done_threshold": done_threshold,
        "done_positives": int(done.sum()),
        "done_predicted": int(fired.sum()),
        "done_precision": true_positives / int(fired.sum()) if fired.any() else None,
        "done_recall": true_positives / int(done.sum()) if done.any() else None,
    }


def write_dream_video(
    ckpt: str | os.PathLike | WorldModel,
    video: str | os.PathLike,
    steps: int = VIDEO_STEPS,
    temperature: float = VIDEO_TEMPERATURE,
    starts: Starts = None,
    seed: int = VIDEO_SEED,
    policy: Any = None,
    fps: int = VIDEO_FPS,
    scale: int = 4,
) -> dict[str, Any]:
    """
    Dream one episode (at most ``steps`` steps) and write the VAE decoder's frames as an mp4 video (OpenCV).

    :param video: the .mp4 file to write
    :param policy: anything with SB3's ``predict``; None: a fixed gentle-gas action (0, 0.3, 0)
    :return: steps dreamt, dream return, whether the done head ended it, and the real frames used
    """
    import cv2

    path = Path(video)
    if path.suffix.lower() != ".mp4":
        raise UserError(f"video '{path}': give an .mp4 file")
    env = WorldModelDreamEnv(ckpt, temperature, starts, max_episode_steps=steps, render_mode="rgb_array")
    observation, _ = env.reset(seed=seed)
    frames = [env.render()]
    total, terminated = 0.0, False
    for _ in range(steps):
        if policy is None:
            action = np.array([0.0, 0.3, 0.0], np.float32)
        else:
            action, _ = policy.predict(observation, deterministic=True)
        observation, reward, terminated, truncated, _ = env.step(action)
        total += reward
        frames.append(env.render())
        if terminated or truncated:
            break
    env.close()
    size = (frames[0].shape[1] * scale, frames[0].shape[0] * scale)
    frames = [cv2.resize(f, size, interpolation=cv2.INTER_NEAREST) for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")  # cv2 picks the container from the suffix
    try:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
        if not writer.isOpened():
            raise UserError(f"video '{path}': OpenCV cannot write mp4 files there")
        for f in frames:
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        writer.release()
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return {"steps": len(frames) - 1, "return": total, "terminated": bool(terminated), "real_frames": env.real_frames}


__all__ = [
    "DREAM_MAX_STEPS",
    "DreamConfig",
    "DreamStarts",
    "Dreamer",
    "WorldModelDreamEnv",
    "WorldModelDreamVecEnv",
    "head_metrics",
    "sample_mixture",
    "write_dream_video",
]
