"""Action repeat: an agent decides every k frames (the frame skip of Atari agents, without max-pooling)."""

from __future__ import annotations

import gymnasium as gym


class ActionRepeat(gym.Wrapper):
    """
    Apply each action for ``repeat`` consecutive env steps, summing their rewards, and return the last step's
    observation; an episode that ends on an inner step ends there. Put it outside
    :class:`~sb3_worldmodel.wrappers.WorldModelObsWrapper`: the world model then still reads every frame, and
    its h advances once per frame as in its training data. ``info["frames"]`` counts the env steps taken.

    :param env: the env to wrap
    :param repeat: env steps per action (1: no change)
    """

    def __init__(self, env: gym.Env, repeat: int) -> None:
        if repeat < 1:
            raise ValueError(f"repeat must be >= 1, got {repeat}")
        super().__init__(env)
        self.repeat = repeat

    def step(self, action):
        total, frames = 0.0, 0
        while True:
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            frames += 1
            if terminated or truncated or frames == self.repeat:
                return obs, total, terminated, truncated, {**info, "frames": frames}


def repeat_actions(env: gym.Env, repeat: int) -> gym.Env:
    """``env`` in an :class:`ActionRepeat` of ``repeat`` steps, or unchanged for 1 (no wrapper on the step path)."""
    return ActionRepeat(env, repeat) if repeat > 1 else env
