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
