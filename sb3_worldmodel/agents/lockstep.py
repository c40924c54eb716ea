"""
Linear-controller episodes played in lock-step: every step, the episodes of a batch each step their own env, then
share one VAE encode and one LSTM step. At batch 1 the world model costs more per step than the fast env
(docs/performance.md); batched, its cost per episode falls several-fold, and this is what makes a CMA-ES
generation cheaper.

An episode that ends leaves the batch, so a batch costs what its episodes cost rather than batch x the longest.
That is why this is not :class:`~sb3_worldmodel.wrappers.VecWorldModel` over a VecEnv: a VecEnv resets an env
whose episode ended and keeps stepping it, so a generation whose candidates die early (the no-progress cut) would
pay for steps nobody reads.

Each episode is the one that :class:`~sb3_worldmodel.wrappers.WorldModelObsWrapper` gives: h_0 = 0 and z = the VAE
mean; only float rounding in the batched calls differs, and it depends on how the episodes are grouped, never
on which process plays them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch

from sb3_worldmodel.agents.controller import LinearController
from sb3_worldmodel.models.world_model import WorldModel


def batch_slices(count: int, batch: int) -> list[slice]:
    """``count`` items in ceil(count / batch) contiguous groups of near-equal size (each at most ``batch``)."""
    groups = max(1, -(-count // batch))
    bounds = np.linspace(0, count, groups + 1).round().astype(int)
    return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


class LockstepEpisodes:
    """
    Plays linear controllers on their seeds together, with one world model and one raw env per episode of the
    largest batch seen (built on first use and reused: ``reset(seed=...)`` rebuilds the track).

    :param world_model: the frozen world model
    :param make_env: builds one raw CarRacing env (96x96x3 frames), with any training-only cut already applied
    """

    def __init__(self, world_model: WorldModel, make_env: Callable[[], gym.Env]) -> None:
        self.world_model = world_model
        self._make_env = make_env
        self.envs: list[gym.Env] = []

    def play(self, controllers: Sequence[LinearController], seeds: Sequence[int]) -> list[tuple[float, int]]:
        """
        Controller i plays one episode from ``reset(seed=seeds[i])`` to its end.

        :return: (return, length) of each episode, in the order of ``controllers``
        """
        count = len(controllers)
        while len(self.envs) < count:
            self.envs.append(self._make_env())
        wm = self.world_model
        frames = np.stack([env.reset(seed=int(seed))[0] for env, seed in zip(self.envs[:count], seeds, strict=True)])
        z = wm.encode(frames)
        h, c = wm.initial_state(count)
        returns, lengths = [0.0] * count, [0] * count
        alive = list(range(count))
        while alive:
            observations = torch.cat([z, h], dim=1).cpu().numpy().astype(np.float32, copy=False)
            actions = np.stack([controllers[i].act(observations[row]) for row, i in enumerate(alive)])
            going, next_frames = [], []
            for row, i in enumerate(alive):
                frame, reward, terminated, truncated, _ = self.envs[i].step(actions[row])
                returns[i] += float(reward)
                lengths[i] += 1
                if not (terminated or truncated):
                    going.append(row)
                    next_frames.append(frame)
            if not going:
                break
            rows = torch.as_tensor(going, device=z.device)
            h, c = wm.step(z[rows], actions[going], (h[rows], c[rows]))
            z = wm.encode(np.stack(next_frames))
            alive = [alive[row] for row in going]
        return list(zip(returns, lengths, strict=True))

    def close(self) -> None:
        for env in self.envs:
            env.close()
        self.envs = []
