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


SKIPPED_TILE_CHARGES = ("end", "skip")
"""When :class:`SkippedTilePenalty` charges: at the episode's end, or at the step that leaves each tile behind."""


class SkippedTilePenalty(gym.Wrapper):
    """
    Subtract ``penalty`` for every tile the car leaves behind unvisited.

    A CarRacing-v3 lap ends only once every tile has been visited (gymnasium sets ``new_lap`` on a first visit of
    tile 0 only, and the car starts on it). A car that cuts a corner past a tile therefore never finishes: it
    drives on to step 1000 and the env's step cost eats the points its lap earned, a cost that a training
    episode ended early by :class:`NoProgressTermination` mostly does not see. This wrapper charges it instead.

    ``charge="end"`` charges at the episode's end, ``penalty`` per tile below the furthest one visited that was
    never visited (:func:`skipped_tiles`): what an episode's return needs (CMA-ES). ``charge="skip"`` charges each
    tile at the step that leaves it behind and pays the charge back if the car visits it later, so that a learner
    from single steps (SAC's critics, PPO's advantages) sees the cost where the corner was cut, not hundreds of
    steps later. There the furthest tile moves forward only, by at most a quarter of the track per new tile, so
    that a car turned round at the start (onto the last tiles) is not charged for the whole track. Either way the
    count at the end goes to ``info["skipped_tiles"]``. Wrap it outside the other wrappers, so that every end is
    charged.

    :param env: a CarRacing env (or one wrapping it)
    :param penalty: subtracted per skipped tile
    :param charge: "end" or "skip" (see above)
    """

    def __init__(self, env: gym.Env, penalty: float, charge: str = "end") -> None:
        if penalty < 0:
            raise ValueError(f"penalty must be >= 0, got {penalty}")
        if charge not in SKIPPED_TILE_CHARGES:
            raise ValueError(f"charge must be one of {', '.join(map(repr, SKIPPED_TILE_CHARGES))}, got {charge!r}")
        super().__init__(env)
        self.penalty = penalty
        self.charge = charge
        self._reached = 0
        self._visited: set[int] = set()
        self._skipped = 0

    def reset(self, **kwargs: Any):
        result = self.env.reset(**kwargs)
        self._reached, self._visited, self._skipped = 0, set(), 0
        if self.charge == "skip":
            self._skipped = self._count_skipped()
        return result

    def _count_skipped(self) -> int:
        """Tiles left behind the furthest tile reached going forward (rescanned only when a tile was first visited)."""
        car_racing = self.env.unwrapped
        if car_racing.tile_visited_count == len(self._visited):  # no first visit this step: skip the scan
            return self._skipped
        road = car_racing.road
        visited = {tile.idx for tile in road if tile.road_visited}
        max_step = len(road) // 4
        for idx in sorted(visited - self._visited):
            if self._reached < idx <= self._reached + max_step:
                self._reached = idx
        self._visited = visited
        return sum(1 for idx in range(self._reached) if idx not in visited)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.charge == "skip":
            skipped = self._count_skipped()
            reward -= self.penalty * (skipped - self._skipped)
            self._skipped = skipped
        elif terminated or truncated:
            skipped = skipped_tiles(self.env.unwrapped)
            reward -= self.penalty * skipped
        if terminated or truncated:
            info = {**info, "skipped_tiles": skipped}
        return obs, reward, terminated, truncated, info
