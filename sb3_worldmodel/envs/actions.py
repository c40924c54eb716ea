"""
The action space an SB3 agent acts in, and how its actions become CarRacing's ``[steer, gas, brake]``.

CarRacing's own space has gas and brake in [0, 1]. A squashed policy (SAC, TQC, DDPG) rescales its tanh outputs to
that box, so at its centre (the start of training) it brakes at 0.5 while giving gas at 0.5, and the car crawls.
``"clip_brake"`` gives the agent [-1, 1]^3 instead and maps it as World Models' controller does: gas = (a + 1) / 2,
brake = clip(a, 0, 1), so half the brake's range, the centre included, is no brake at all. ``"no_brake"`` gives it
[-1, 1]^2, steer and gas mapped the same way, and never brakes: the car slows by releasing the gas alone.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np

from sb3_worldmodel.errors import UserError

AGENT_ACTION_SPACE = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
"""What an agent with ``action_map: clip_brake`` acts in."""
NO_BRAKE_ACTION_SPACE = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
"""What an agent with ``action_map: no_brake`` acts in: steer and gas."""


def clip_brake_actions(action: np.ndarray) -> np.ndarray:
    """
    Actions in [-1, 1]^3 (or a batch of them) -> CarRacing's [steer, gas, brake]: steer = a0, gas = (a1 + 1) / 2,
    brake = clip(a2, 0, 1). Values outside [-1, 1] are clipped first; the dtype is kept.
    """
    action = np.clip(action, -1.0, 1.0)
    action[..., 1] = (action[..., 1] + 1.0) / 2.0
    action[..., 2] = np.clip(action[..., 2], 0.0, 1.0)
    return action


def no_brake_actions(action: np.ndarray) -> np.ndarray:
    """
    Actions in [-1, 1]^2 (or a batch of them) -> CarRacing's [steer, gas, brake]: steer = a0, gas = (a1 + 1) / 2,
    brake = 0. Values outside [-1, 1] are clipped first; the dtype is kept.
    """
    action = np.clip(action, -1.0, 1.0)
    mapped = np.zeros((*action.shape[:-1], 3), dtype=action.dtype)
    mapped[..., 0] = action[..., 0]
    mapped[..., 1] = (action[..., 1] + 1.0) / 2.0
    return mapped


def check_action_map(action_map: str) -> None:
    if action_map not in ACTION_MAPS:
        raise UserError(f"action_map: {action_map!r} is not one of {', '.join(map(repr, ACTION_MAPS))}")


class _AgentActions(gym.ActionWrapper):
    """An agent acts in ``agent_space`` and the env receives ``to_car_racing`` of its actions."""

    agent_space: gym.spaces.Box
    to_car_racing: Callable[[np.ndarray], np.ndarray]

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.action_space = self.agent_space

    def action(self, action):
        return self.to_car_racing(np.asarray(action, dtype=np.float32))


class ClipBrakeActions(_AgentActions):
    """
    An agent acts in [-1, 1]^3 and the env receives :func:`clip_brake_actions` of it. Put it outside
    :class:`~sb3_worldmodel.wrappers.WorldModelObsWrapper`, so that the world model reads CarRacing's actions, as
    in its training data.
    """

    agent_space = AGENT_ACTION_SPACE
    to_car_racing = staticmethod(clip_brake_actions)


class NoBrakeActions(_AgentActions):
    """An agent acts in [-1, 1]^2 (steer, gas) and the env receives :func:`no_brake_actions` of it (put it where
    :class:`ClipBrakeActions` goes)."""

    agent_space = NO_BRAKE_ACTION_SPACE
    to_car_racing = staticmethod(no_brake_actions)


_WRAPPERS = {"clip_brake": ClipBrakeActions, "no_brake": NoBrakeActions}

ACTION_MAPS = ("env", *_WRAPPERS)
"""``"env"``: CarRacing's own action box, unchanged; ``"clip_brake"``: :func:`clip_brake_actions` on [-1, 1]^3;
``"no_brake"``: :func:`no_brake_actions` on [-1, 1]^2."""


def map_actions(env: gym.Env, action_map: str) -> gym.Env:
    """``env`` in the action map's wrapper (:class:`ClipBrakeActions`, :class:`NoBrakeActions`), unchanged for
    ``"env"``."""
    check_action_map(action_map)
    return _WRAPPERS[action_map](env) if action_map in _WRAPPERS else env


def map_vec_actions(venv, action_map: str):
    """The VecEnv counterpart of :func:`map_actions`."""
    from sb3_worldmodel.envs.vec_actions import VecMappedActions  # SB3: only where vector envs are made

    check_action_map(action_map)
    return VecMappedActions(venv, _WRAPPERS[action_map]) if action_map in _WRAPPERS else venv
