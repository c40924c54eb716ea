"""Gymnasium and SB3 wrappers that turn CarRacing frames into World Model observations [z_t, h_t]."""

from __future__ import annotations

import multiprocessing
import os
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from sb3_worldmodel.errors import UserError
from sb3_worldmodel.world_model import WorldModel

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
