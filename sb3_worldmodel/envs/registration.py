"""
The env ids, and the registration of ``"sb3_worldmodel/CarRacingFast-v3"`` with Gymnasium, which importing this
module (and so ``sb3_worldmodel`` or ``sb3_worldmodel.envs``) does. The env class itself, and Box2D and pygame
with it, is imported only when an env is made.
"""

from __future__ import annotations

import gymnasium as gym

STOCK_ENV_ID = "CarRacing-v3"
FAST_ENV_ID = "sb3_worldmodel/CarRacingFast-v3"
# ``gym.make`` imports the module before the lookup, so this form also works in fresh (spawned) processes.
FAST_ENV_ID_QUALIFIED = f"sb3_worldmodel.envs:{FAST_ENV_ID}"
DEFAULT_ENV_ID = FAST_ENV_ID


def register_fast_env() -> None:
    """Register the fast env under :data:`FAST_ENV_ID`, with stock CarRacing-v3's episode limit and threshold."""
    if FAST_ENV_ID in gym.registry:
        return
    stock = gym.spec(STOCK_ENV_ID)
    gym.register(
        id=FAST_ENV_ID,
        entry_point="sb3_worldmodel.envs.car_racing:FastCarRacing",
        max_episode_steps=stock.max_episode_steps,
        reward_threshold=stock.reward_threshold,
    )


register_fast_env()
