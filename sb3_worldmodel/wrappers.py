"""Gymnasium and SB3 wrappers that turn CarRacing frames into World Model observations [z_t, h_t]."""

from __future__ import annotations

import multiprocessing
import os
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from sb3_worldmodel.errors import UserError
from sb3_worldmodel.models.world_model import WorldModel

FRAME_SHAPE = (96, 96, 3)


def load_world_model(ckpt: str | os.PathLike | WorldModel, device: torch.device | str = "cpu") -> WorldModel:
    """A loaded :class:`WorldModel` as it is, or one loaded from a checkpoint path."""
    if isinstance(ckpt, WorldModel):
        return ckpt.to(device).eval()
    return WorldModel.load(ckpt, device=device)


def _limit_torch_threads_in_workers() -> None:
    # In SubprocVecEnv / evaluation workers every process would otherwise start one thread per core
    # and they would all fight for the same cores.
    if multiprocessing.parent_process() is not None:
        torch.set_num_threads(1)


def check_frame_env(observation_space: gym.Space, action_space: gym.Space, action_dim: int, what: str) -> None:
    """Raise a clear error unless the env gives 96x96x3 uint8 frames and a ``action_dim``-d Box action."""
    if not (
        isinstance(observation_space, gym.spaces.Box)
        and observation_space.shape == FRAME_SHAPE
        and observation_space.dtype == np.uint8
    ):
        raise UserError(
            f"{what}: needs an env with 96x96x3 uint8 frames (CarRacing-v3), got observation space {observation_space}"
        )
    if not (isinstance(action_space, gym.spaces.Box) and action_space.shape == (action_dim,)):
        raise UserError(
            f"{what}: the world model was trained with {action_dim}-d Box actions, got action space {action_space}"
        )


def world_model_observation_space(world_model: WorldModel) -> gym.spaces.Box:
    """Box(-inf, inf, (z_size + hidden_size,), float32)."""
    return gym.spaces.Box(-np.inf, np.inf, (world_model.config.obs_size,), np.float32)


class WorldModelObsWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """
    Replace CarRacing frames by the World Model observation [z_t, h_t] (288 floats by default).

    ``reset`` sets h = 0 and encodes the first frame; ``step(a_t)`` steps the env, then advances
    h_{t+1} = LSTM(z_t, a_t, h_t), then encodes frame_{t+1}. It is a ``gym.Wrapper`` rather than an
    ``ObservationWrapper`` because the recurrent state needs the action.

    :param env: an env with 96x96x3 uint8 frames and 3-d Box actions (CarRacing-v3)
    :param ckpt: path of a world-model checkpoint, or a loaded :class:`WorldModel`
    :param device: torch device of the world model
    :param sample_z: use z ~ N(mu, sigma^2) instead of the mean (seeded by ``reset(seed=...)``)
    """

    def __init__(
        self,
        env: gym.Env,
        ckpt: str | os.PathLike | WorldModel,
        device: torch.device | str = "cpu",
        sample_z: bool = False,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, ckpt=ckpt, device=device, sample_z=sample_z)
        super().__init__(env)
        _limit_torch_threads_in_workers()
        self.world_model = load_world_model(ckpt, device)
        check_frame_env(
            env.observation_space, env.action_space, self.world_model.config.action_dim, "WorldModelObsWrapper"
        )
        self.observation_space = world_model_observation_space(self.world_model)
        self.sample_z = sample_z
        self._generator = torch.Generator(device=self.world_model.device)
        self._z: torch.Tensor | None = None
        self._state = self.world_model.initial_state(1)

    @property
    def hidden(self) -> np.ndarray:
        """The current LSTM hidden state h_t (hidden_size,)."""
        return self._state[0][0].cpu().numpy()

    def _encode(self, frame: np.ndarray) -> torch.Tensor:
        return self.world_model.encode(frame[None], sample=self.sample_z, generator=self._generator)

    def _observation(self) -> np.ndarray:
        return torch.cat([self._z[0], self._state[0][0]]).cpu().numpy().astype(np.float32, copy=False)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        frame, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self._generator.manual_seed(seed)
        self._state = self.world_model.initial_state(1)
        self._z = self._encode(frame)
        return self._observation(), info

    def step(self, action):
        frame, reward, terminated, truncated, info = self.env.step(action)
        self._state = self.world_model.step(self._z, np.asarray(action, dtype=np.float32), self._state)
        self._z = self._encode(frame)
        return self._observation(), reward, terminated, truncated, info


class VecWorldModel(VecEnvWrapper):
    """
    Batched :class:`WorldModelObsWrapper` for SB3 VecEnvs: raw frames from every env go through one VAE
    encode and one LSTM step per step. Observations equal the per-env wrapper's, across episode boundaries:
    ``infos[i]["terminal_observation"]`` is transformed too, and h is reset for the envs that are done.

    :param venv: a VecEnv of raw CarRacing frames (96x96x3 uint8) with 3-d Box actions
    :param ckpt: path of a world-model checkpoint, or a loaded :class:`WorldModel`
    :param device: torch device of the world model
    :param sample_z: use z ~ N(mu, sigma^2) instead of the mean
    :param seed: seed of the generator used when ``sample_z`` is True
    """

    def __init__(
        self,
        venv: VecEnv,
        ckpt: str | os.PathLike | WorldModel,
        device: torch.device | str = "cpu",
        sample_z: bool = False,
        seed: int | None = None,
    ) -> None:
        world_model = load_world_model(ckpt, device)
        check_frame_env(venv.observation_space, venv.action_space, world_model.config.action_dim, "VecWorldModel")
        super().__init__(venv, observation_space=world_model_observation_space(world_model))
        self.world_model = world_model
        self.sample_z = sample_z
        self._generator = torch.Generator(device=world_model.device)
        if seed is not None:
            self._generator.manual_seed(seed)
        self._state = world_model.initial_state(self.num_envs)
        self._z: torch.Tensor | None = None
        self._actions: np.ndarray | None = None

    def _encode(self, frames: np.ndarray) -> torch.Tensor:
        return self.world_model.encode(frames, sample=self.sample_z, generator=self._generator)

    def _observations(self, z: torch.Tensor, hidden: torch.Tensor) -> np.ndarray:
        return torch.cat([z, hidden], dim=1).cpu().numpy().astype(np.float32, copy=False)

    def reset(self) -> np.ndarray:
        frames = self.venv.reset()
        self._state = self.world_model.initial_state(self.num_envs)
        self._z = self._encode(frames)
        return self._observations(self._z, self._state[0])

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float32)
        self.venv.step_async(actions)

    def step_wait(self):
        frames, rewards, dones, infos = self.venv.step_wait()
        h, c = self.world_model.step(self._z, self._actions, self._state)
        done_envs = np.flatnonzero(dones)
        terminal = [int(i) for i in done_envs if infos[i].get("terminal_observation") is not None]
        # One encode for this step's frames and the terminal frames of the envs that just finished.
        batch = (
            np.concatenate([frames, np.stack([infos[i]["terminal_observation"] for i in terminal])])
            if terminal
            else frames
        )
        z_all = self._encode(batch)
        self._z = z_all[: self.num_envs]
        if terminal:
            terminal_obs = self._observations(z_all[self.num_envs :], h[terminal])
            for row, i in enumerate(terminal):
                infos[i]["terminal_observation"] = terminal_obs[row]
        observations = self._observations(self._z, h)
        if len(done_envs):
            reset = torch.as_tensor(done_envs, device=h.device)
            h, c = h.index_fill(0, reset, 0.0), c.index_fill(0, reset, 0.0)
            observations[done_envs, self.world_model.config.z_size :] = 0.0
        self._state = (h, c)
        return observations, rewards, dones, infos
