"""The project's env factory: CarRacing-v3, fast (pixel-identical) by default."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from sb3_worldmodel.envs.shaping import NoProgressTermination, SkippedTilePenalty


def make_car_racing(fast: bool = True, render_mode: str | None = None, **kwargs: Any) -> gym.Env:
    """
    Create CarRacing-v3 (``gym.make``, so with the usual TimeLimit of 1000 steps).

    :param fast: use :class:`FastCarRacing` (identical observations, ~3.5x the steps/s) when the installed
        gymnasium matches the verified one, else stock ``CarRacing-v3``.
    :param render_mode: ``None``, ``"rgb_array"``, ``"state_pixels"`` or ``"human"``.
    :param kwargs: forwarded to ``gym.make`` (``continuous``, ``domain_randomize``, ``lap_complete_percent``,
        ``max_episode_steps``, ...).
    :return: the environment.
    """
    from sb3_worldmodel.envs.car_racing import resolve_env_id  # Box2D and pygame: when an env is made

    return gym.make(resolve_env_id(fast), render_mode=render_mode, **kwargs)


def env_id(fast: bool = True) -> str:
    """Gym id of the CarRacing-v3 flavour the agents run on (the fast, pixel-identical one by default)."""
    from sb3_worldmodel.envs.car_racing import resolve_env_id

    return resolve_env_id(fast)


def make_raw_env(
    fast: bool = True,
    render_mode: str | None = None,
    max_episode_steps: int | None = None,
    no_progress_patience: int | None = None,
    no_progress_penalty: float = 0.0,
    skipped_tile_penalty: float = 0.0,
    skipped_tile_charge: str = "end",
) -> gym.Env:
    """
    A CarRacing-v3 env with raw 96x96x3 frames.

    :param fast: the fast pixel-identical CarRacing (:mod:`sb3_worldmodel.envs.car_racing`) instead of gymnasium's
    :param render_mode: ``"rgb_array"`` for videos
    :param max_episode_steps: cut episodes after this many steps (None: the env's 1000)
    :param no_progress_patience: training only: end episodes after this many consecutive negative-reward steps
        (:class:`NoProgressTermination`; None: never)
    :param no_progress_penalty: training only: subtracted from the reward of the step that ends such an episode
    :param skipped_tile_penalty: training only: charged per tile left behind unvisited when an episode ends
        (:class:`SkippedTilePenalty`; 0: off)
    :param skipped_tile_charge: "end" (at the episode's end) or "skip" (at the step that leaves a tile behind)
    """
    kwargs: dict[str, Any] = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    env = make_car_racing(fast=fast, render_mode=render_mode, **kwargs)
    if no_progress_patience is not None:
        env = NoProgressTermination(env, no_progress_patience, no_progress_penalty)
    if skipped_tile_penalty:
        env = SkippedTilePenalty(env, skipped_tile_penalty, skipped_tile_charge)
    return env
