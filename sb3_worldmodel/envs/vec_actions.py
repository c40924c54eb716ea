"""The VecEnv counterpart of the action maps (:mod:`sb3_worldmodel.envs.actions`), apart so that reading the maps
(agent configs do, and so ``sb3-wm COMMAND --help``) imports neither SB3 nor torch."""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper


class VecMappedActions(VecEnvWrapper):
    """The VecEnv counterpart of an action map's wrapper (``ClipBrakeActions`` or ``NoBrakeActions``), put outside
    ``VecWorldModel`` for the same reason."""

    def __init__(self, venv, single) -> None:
        super().__init__(venv, action_space=single.agent_space)
        self.to_car_racing = single.to_car_racing

    def step_async(self, actions: np.ndarray) -> None:
        self.venv.step_async(self.to_car_racing(np.asarray(actions, dtype=np.float32)))

    def step_wait(self):
        return self.venv.step_wait()

    def reset(self):
        return self.venv.reset()
