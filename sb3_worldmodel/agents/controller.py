"""The World Models controller: a linear map a = squash(W [z, h] + b), 867 parameters for 288-d observations."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import atomic_write, not_a_file


def squash_actions(raw: np.ndarray) -> np.ndarray:
    """World Models' squashing: steering tanh in [-1, 1]; gas and brake (tanh + 1) / 2 in [0, 1]."""
    action = np.tanh(raw)
    action[..., 1:] = (action[..., 1:] + 1.0) / 2.0
    return action


class LinearController:
    """
    a = squash(W obs + b), with :func:`squash_actions`. Offers SB3's ``predict`` so ``evaluate_policy`` works on it.

    :param weight: W, shape (action_dim, obs_size)
    :param bias: b, shape (action_dim,)
    """

    def __init__(self, weight: np.ndarray, bias: np.ndarray) -> None:
        weight, bias = np.asarray(weight, dtype=np.float64), np.asarray(bias, dtype=np.float64)
        assert weight.ndim == 2 and bias.shape == (weight.shape[0],), (
            f"LinearController: weight must be (action_dim, obs_size) and bias (action_dim,), "
            f"got {weight.shape} and {bias.shape}"
        )
        self.weight, self.bias = weight, bias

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
    def from_params(cls, params: np.ndarray, obs_size: int = 288, action_dim: int = 3) -> LinearController:
        """From a flat vector: W row by row, then b."""
        params = np.asarray(params, dtype=np.float64)
        expected = cls.n_params(obs_size, action_dim)
        assert params.shape == (expected,), (
            f"LinearController.from_params: expected {expected} parameters for obs {obs_size} and "
            f"{action_dim} actions, got shape {params.shape}"
        )
        split = action_dim * obs_size
        return cls(params[:split].reshape(action_dim, obs_size), params[split:])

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
        return squash_actions(observation @ self.weight.T + self.bias).astype(np.float32)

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
        """Write ``weight`` and ``bias`` to an .npz file, atomically."""

        def write(tmp: str) -> None:
            with open(tmp, "wb") as file:  # a file object: np.savez would append ".npz" to a name
                np.savez(file, weight=self.weight, bias=self.bias)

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
                return cls(data["weight"], data["bias"])
        except (OSError, ValueError, KeyError, AssertionError) as exc:
            raise UserError(f"controller '{path}': not a controller file ({exc})") from None

    def __repr__(self) -> str:
        return f"LinearController(obs_size={self.obs_size}, action_dim={self.action_dim})"
