"""
CMA-ES candidates scored inside the dream: every (candidate, seed) episode of a generation is one row of one batched
dream (:class:`~sb3_worldmodel.dream.Dreamer`), with the candidates' linear controllers applied as one batched map.

Common random numbers, as on real tracks: the episodes of one seed start from the same real first frame and share
the MDN's sampling noise, whatever the candidate.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import torch

from sb3_worldmodel.agents.controller import LinearController, squash_actions
from sb3_worldmodel.agents.episodes import like_a_worker
from sb3_worldmodel.dream import DreamConfig, Dreamer, DreamStarts
from sb3_worldmodel.models.world_model import WorldModel
from sb3_worldmodel.wrappers import load_world_model


class DreamRunner:
    """
    :class:`~sb3_worldmodel.agents.episodes.EpisodeRunner`'s ``run`` for linear controllers, in the dream.

    :param world_model: world-model checkpoint or a loaded :class:`WorldModel`
    :param config: temperature, starts, done threshold, time limit
    :param fast_env: fresh real resets (``config.starts`` None) use the fast CarRacing
    :param squash: how the controllers' outputs become actions (see :func:`.controller.squash_actions`)
    """

    workers = 0

    def __init__(
        self,
        world_model: str | os.PathLike | WorldModel,
        config: DreamConfig,
        fast_env: bool = True,
        squash: str = "clip_brake",
    ) -> None:
        self.world_model = load_world_model(world_model)
        self.squash = squash
        self.config = config
        self.dreamer = Dreamer(self.world_model, config)
        self.starts = DreamStarts(self.world_model, config.starts, fast_env)
        self.dream_steps = 0
        """Dream steps taken so far (all episodes)."""

    @property
    def real_frames(self) -> int:
        """Real env frames used so far (fresh resets for the dreams' first frames)."""
        return self.starts.real_frames

    def run(
        self, seeds: Sequence[int], deterministic: bool = True, params: Sequence[np.ndarray] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        :param seeds: episode seeds: each picks a first frame and the MDN's noise
        :param params: linear-controller parameter vectors; every one plays every seed
        :return: returns and lengths, each (len(params), len(seeds))
        """
        if params is None:
            raise ValueError("DreamRunner runs linear-controller parameters; pass params")
        with like_a_worker():  # small batches: one torch thread is fastest, and never fights the workers
            return self._run(seeds, params)

    @torch.no_grad()
    def _run(self, seeds: Sequence[int], params: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        wm = self.world_model
        obs_size, action_dim = wm.config.obs_size, wm.config.action_dim
        controllers = [LinearController.from_params(p, obs_size, action_dim, self.squash) for p in params]
        weight = np.stack([c.weight for c in controllers])  # (P, A, O)
        bias = np.stack([c.bias for c in controllers])  # (P, A)
        n_params, n_seeds = len(controllers), len(seeds)
        rngs = [np.random.default_rng(int(seed)) for seed in seeds]
        generators = [torch.Generator(device=wm.device).manual_seed(int(seed)) for seed in seeds]
        z0 = torch.cat([self.starts.sample(rng, 1) for rng in rngs])  # (S, Z)
        z = z0.repeat(n_params, 1)  # candidate-major: row p * S + s
        state = wm.initial_state(n_params * n_seeds)
        returns = np.zeros((n_params, n_seeds))
        lengths = np.zeros((n_params, n_seeds), dtype=np.int64)
        running = np.ones((n_params, n_seeds), dtype=bool)
        for _ in range(self.config.max_episode_steps):
            obs = torch.cat([z, state[0]], dim=1).cpu().numpy().astype(np.float64).reshape(n_params, n_seeds, -1)
            raw = np.einsum("pao,pso->psa", weight, obs) + bias[:, None]
            actions = squash_actions(raw, self.squash).astype(np.float32)
            noise = [self.dreamer.noise(1, g) for g in generators]
            uniform = torch.cat([u for u, _ in noise]).repeat(n_params)
            normal = torch.cat([n for _, n in noise]).repeat(n_params, 1)
            z, state, rewards, terminated = self.dreamer.step(
                z, actions.reshape(n_params * n_seeds, -1), state, uniform, normal
            )
            returns += np.where(running, rewards.reshape(n_params, n_seeds), 0.0)
            lengths += running
            self.dream_steps += int(running.sum())
            running &= ~terminated.reshape(n_params, n_seeds)
            if not running.any():
                break
        return returns, lengths

    def close(self) -> None:
        self.starts.close()

    def __enter__(self) -> DreamRunner:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
