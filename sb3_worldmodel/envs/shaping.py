"""
Training-only episode shaping. Evaluation and model selection never use it: their episodes are CarRacing's own.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym


class NoProgressTermination(gym.Wrapper):
    """
    End an episode after ``patience`` consecutive steps of negative reward.

    In CarRacing every step costs 0.1 and only a newly visited track tile pays, so a run of negative rewards
    means the car makes no progress: it stands, spins or has left the track. Ending the episode there (the
    attention agent's out-of-track cap) keeps a training budget from being spent on frames that teach nothing.
    The end is reported as ``terminated`` with ``info["no_progress"] = True``. Without a penalty, ending there
    costs a learner little (a stuck car's remaining -0.1s are simply gone), so a policy may learn to stop;
    ``penalty`` is subtracted from the reward of the step that ends the episode.

    :param env: the env to wrap
    :param patience: consecutive negative-reward steps that end the episode
    :param penalty: subtracted from the final step's reward when the episode ends this way
    """

    def __init__(self, env: gym.Env, patience: int, penalty: float = 0.0) -> None:
        if patience < 1:
            raise ValueError(f"patience must be >= 1, got {patience}")
        if penalty < 0:
            raise ValueError(f"penalty must be >= 0, got {penalty}")
        super().__init__(env)
        self.patience = patience
        self.penalty = penalty
        self._run = 0

    def reset(self, **kwargs: Any):
        self._run = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._run = self._run + 1 if reward < 0 else 0
        if self._run >= self.patience and not (terminated or truncated):
            terminated = True
            reward -= self.penalty
            info = {**info, "no_progress": True}
        return obs, reward, terminated, truncated, info


def skipped_tiles(car_racing: Any) -> int:
    """Tiles of a CarRacing track left unvisited behind the furthest tile visited (its ``road`` tiles by index)."""
    furthest = max((tile.idx for tile in car_racing.road if tile.road_visited), default=0)
    return sum(1 for tile in car_racing.road if not tile.road_visited and tile.idx < furthest)


class SkippedTilePenalty(gym.Wrapper):
    """
    At the end of an episode, subtract ``penalty`` for every tile the car left behind unvisited.

    A CarRacing-v3 lap ends only once every tile has been visited (gymnasium sets ``new_lap`` on a first visit of
    tile 0 only, and the car starts on it). A car that cuts a corner past a tile therefore never finishes: it
    drives on to step 1000 and the env's step cost eats the points its lap earned, a cost that a training
    episode ended early by :class:`NoProgressTermination` mostly does not see. This wrapper charges it at the
    episode's end instead, as ``penalty`` per tile below the furthest one visited that was never visited; the
    count goes to ``info["skipped_tiles"]``. Wrap it outside the other wrappers, so that every end is charged.

    :param env: a CarRacing env (or one wrapping it)
    :param penalty: subtracted per skipped tile from the reward of the episode's last step
    """

    def __init__(self, env: gym.Env, penalty: float) -> None:
        if penalty < 0:
            raise ValueError(f"penalty must be >= 0, got {penalty}")
        super().__init__(env)
        self.penalty = penalty

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            skipped = skipped_tiles(self.env.unwrapped)
            reward -= self.penalty * skipped
            info = {**info, "skipped_tiles": skipped}
        return obs, reward, terminated, truncated, info
