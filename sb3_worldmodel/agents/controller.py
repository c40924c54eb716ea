"""The World Models controller: a linear map a = squash(W [z, h] + b), 867 parameters for 288-d observations."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from sb3_worldmodel.envs.actions import clip_brake_actions
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import atomic_write, not_a_file


def squash_actions(raw: np.ndarray, squash: str = "clip_brake") -> np.ndarray:
    """
    The controller's raw outputs W obs + b -> CarRacing actions [steer, gas, brake]; steer = tanh in [-1, 1].

    :param squash: ``"clip_brake"`` (World Models' carracing/model.py, the default): gas = (tanh + 1) / 2,
        brake = clip(tanh, 0, 1), so the brake is off over half its range and at W = 0; ``"affine"``: gas and
        brake = (tanh + 1) / 2, which brakes at 0.5 at W = 0 (this project's squashing before the choice was
        measured; docs/results.md)
    """
    action = np.tanh(raw)
    if squash == "clip_brake":
        return clip_brake_actions(action)
    if squash != "affine":
        raise UserError(f"squash: {squash!r} is not one of {', '.join(SQUASHES)}")
    action[..., 1:] = (action[..., 1:] + 1.0) / 2.0
    return action


SQUASHES = ("clip_brake", "affine")
"""The action squashings a controller can use (:func:`squash_actions`)."""


class LinearController:
    """
    a = squash(W obs + b), with :func:`squash_actions`. Offers SB3's ``predict`` so ``evaluate_policy`` works on it.

    :param weight: W, shape (action_dim, obs_size)
    :param bias: b, shape (action_dim,)
    :param squash: how raw outputs become actions (:data:`SQUASHES`)
    """

    def __init__(self, weight: np.ndarray, bias: np.ndarray, squash: str = "clip_brake") -> None:
        if squash not in SQUASHES:
            raise UserError(f"squash: {squash!r} is not one of {', '.join(SQUASHES)}")
        weight, bias = np.asarray(weight, dtype=np.float64), np.asarray(bias, dtype=np.float64)
        assert weight.ndim == 2 and bias.shape == (weight.shape[0],), (
            f"LinearController: weight must be (action_dim, obs_size) and bias (action_dim,), "
            f"got {weight.shape} and {bias.shape}"
        )
        self.weight, self.bias, self.squash = weight, bias, squash

    @property
    def obs_size(self) -> int:
        return self.weight.shape[1]

    @property
    def action_dim(self) -> int:
        return self.weight.shape[0]

    @staticmethod
    def n_params(obs_size: int = 288, action_dim: int = 3) -> int:
        """Size of the parameter vector: action_dim x (obs_size + 1) (867 for 288 and 3)."""
        return action_dim * (obs_size + 1)

    @classmethod
    def from_params(
        cls, params: np.ndarray, obs_size: int = 288, action_dim: int = 3, squash: str = "clip_brake"
    ) -> LinearController:
        """From a flat vector: W row by row, then b."""
        params = np.asarray(params, dtype=np.float64)
        expected = cls.n_params(obs_size, action_dim)
        assert params.shape == (expected,), (
            f"LinearController.from_params: expected {expected} parameters for obs {obs_size} and "
            f"{action_dim} actions, got shape {params.shape}"
        )
        split = action_dim * obs_size
        return cls(params[:split].reshape(action_dim, obs_size), params[split:], squash)

    @property
    def params(self) -> np.ndarray:
        """The flat parameter vector (W row by row, then b)."""
        return np.concatenate([self.weight.ravel(), self.bias])

    def act(self, observation: np.ndarray) -> np.ndarray:
        """Actions (float32) for one observation (obs_size,) or a batch (N, obs_size)."""
        observation = np.asarray(observation, dtype=np.float64)
        assert observation.shape[-1] == self.obs_size and observation.ndim in (1, 2), (
            f"LinearController: expected observations of shape ({self.obs_size},) or (N, {self.obs_size}), "
            f"got {observation.shape}; wrap the env with the agent's world model (agent.wrap_env)"
        )
        return squash_actions(observation @ self.weight.T + self.bias, self.squash).astype(np.float32)

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """SB3's ``model.predict``: (action, None). The controller is deterministic; the other arguments are unused."""
        return self.act(observation), None

    def save(self, path: str | os.PathLike) -> None:
        """Write ``weight``, ``bias`` and the squashing to an .npz file, atomically."""

        def write(tmp: str) -> None:
            with open(tmp, "wb") as file:  # a file object: np.savez would append ".npz" to a name
                np.savez(file, weight=self.weight, bias=self.bias, squash=np.array(self.squash))

        atomic_write(path, write)

    @classmethod
    def load(cls, path: str | os.PathLike) -> LinearController:
        """
        :raises UserError: missing or unreadable file
        """
        path = Path(path)
        if reason := not_a_file(path):
            raise UserError(f"controller '{path}': {reason}")
        try:
            with np.load(path) as data:
                return cls(data["weight"], data["bias"], str(data["squash"]))
        except (OSError, ValueError, KeyError, AssertionError) as exc:
            raise UserError(f"controller '{path}': not a controller file ({exc})") from None

    def __repr__(self) -> str:
        return f"LinearController(obs_size={self.obs_size}, action_dim={self.action_dim}, squash={self.squash!r})"
