"""
Observation normalisation of the SB3 agents (``normalize_obs``): in training SB3's ``VecNormalize`` scales each
[z, h] feature by a running mean and variance; beside each model file those statistics are saved as ``.npz``
(arrays only, no pickles), so that selection, evaluation and play scale observations exactly as the policy saw them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import atomic_write

OBS_STATS_FILES = {"last": "obs_stats.npz", "best": "best_obs_stats.npz"}
"""The statistics that go with ``model.zip`` and ``best_model.zip``."""


@dataclass(frozen=True)
class ObservationStats:
    """
    VecNormalize's observation scaling, frozen: ``clip((obs - mean) / sqrt(var + epsilon), -clip, clip)``.

    :param mean: running mean of each observation feature
    :param var: running variance of each feature
    :param clip: bound of the scaled features (VecNormalize's ``clip_obs``)
    :param epsilon: added to the variance (VecNormalize's ``epsilon``)
    """

    mean: np.ndarray
    var: np.ndarray
    clip: float
    epsilon: float

    @classmethod
    def of(cls, vec_normalize) -> ObservationStats:
        """The statistics of a ``VecNormalize`` as they are now."""
        rms = vec_normalize.obs_rms
        return cls(rms.mean.copy(), rms.var.copy(), float(vec_normalize.clip_obs), float(vec_normalize.epsilon))

    def normalize(self, observation: np.ndarray) -> np.ndarray:
        scaled = (observation - self.mean) / np.sqrt(self.var + self.epsilon)
        return np.clip(scaled, -self.clip, self.clip).astype(np.float32)

    def save(self, path: str | os.PathLike) -> None:
        def write(tmp: str) -> None:
            with open(tmp, "wb") as file:  # a file object: np.savez would append ".npz" to a name
                np.savez(file, mean=self.mean, var=self.var, clip=np.array(self.clip), epsilon=np.array(self.epsilon))

        atomic_write(path, write)

    @classmethod
    def load(cls, path: str | os.PathLike, shape: tuple[int, ...]) -> ObservationStats:
        """:raises UserError: the file is missing, or is not a set of statistics of observations of ``shape``"""
        path = Path(path)
        if not path.is_file():
            raise UserError(f"agent folder '{path.parent}': {path.name} is missing (the agent normalises observations)")
        try:
            with np.load(path, allow_pickle=False) as data:
                stats = cls(data["mean"], data["var"], float(data["clip"]), float(data["epsilon"]))
        except Exception as exc:  # a damaged zip raises many kinds
            raise UserError(f"observation statistics '{path}': unreadable ({exc})") from None
        if stats.mean.shape != tuple(shape) or stats.var.shape != tuple(shape):
            raise UserError(
                f"observation statistics '{path}': mean {stats.mean.shape} and var {stats.var.shape}, "
                f"for observations of shape {tuple(shape)}"
            )
        return stats
