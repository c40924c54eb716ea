"""
The action space an SB3 agent acts in, and how its actions become CarRacing's ``[steer, gas, brake]``.

CarRacing's own space has gas and brake in [0, 1]. A squashed policy (SAC, TQC, DDPG) rescales its tanh outputs to
that box, so at its centre (the start of training) it brakes at 0.5 while giving gas at 0.5, and the car crawls.
``"clip_brake"`` gives the agent [-1, 1]^3 instead and maps it as World Models' controller does: gas = (a + 1) / 2,
brake = clip(a, 0, 1), so half the brake's range, the centre included, is no brake at all.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper

from sb3_worldmodel.errors import UserError

ACTION_MAPS = ("env", "clip_brake")
"""``"env"``: CarRacing's own action box, unchanged; ``"clip_brake"``: :func:`clip_brake_actions` on [-1, 1]^3."""

AGENT_ACTION_SPACE = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
"""What an agent with ``action_map: clip_brake`` acts in."""


def clip_brake_actions(action: np.ndarray) -> np.ndarray:
    """
    Actions in [-1, 1]^3 (or a batch of them) -> CarRacing's [steer, gas, brake]: steer = a0, gas = (a1 + 1) / 2,
    brake = clip(a2, 0, 1). Values outside [-1, 1] are clipped first; the dtype is kept.
    """
    action = np.clip(action, -1.0, 1.0)
    action[..., 1] = (action[..., 1] + 1.0) / 2.0
    action[..., 2] = np.clip(action[..., 2], 0.0, 1.0)
    return action


def check_action_map(action_map: str) -> None:
    if action_map not in ACTION_MAPS:
        raise UserError(f"action_map: {action_map!r} is not one of {', '.join(map(repr, ACTION_MAPS))}")


class ClipBrakeActions(gym.ActionWrapper):
    """
    An agent acts in [-1, 1]^3 and the env receives :func:`clip_brake_actions` of it. Put it outside
    :class:`~sb3_worldmodel.wrappers.WorldModelObsWrapper`, so that the world model reads CarRacing's actions, as
    in its training data.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.action_space = AGENT_ACTION_SPACE

    def action(self, action):
        return clip_brake_actions(np.asarray(action, dtype=np.float32))


def map_actions(env: gym.Env, action_map: str) -> gym.Env:
    """``env`` in :class:`ClipBrakeActions` for ``"clip_brake"``, unchanged for ``"env"``."""
    check_action_map(action_map)
    return ClipBrakeActions(env) if action_map == "clip_brake" else env


class VecClipBrakeActions(VecEnvWrapper):
    """The VecEnv counterpart of :class:`ClipBrakeActions` (outside ``VecWorldModel``, for the same reason)."""

    def __init__(self, venv) -> None:
        super().__init__(venv, action_space=AGENT_ACTION_SPACE)

    def step_async(self, actions: np.ndarray) -> None:
        self.venv.step_async(clip_brake_actions(np.asarray(actions, dtype=np.float32)))

    def step_wait(self):
        return self.venv.step_wait()

    def reset(self):
        return self.venv.reset()


def map_vec_actions(venv, action_map: str):
    """The VecEnv counterpart of :func:`map_actions`."""
    check_action_map(action_map)
    return VecClipBrakeActions(venv) if action_map == "clip_brake" else venv
