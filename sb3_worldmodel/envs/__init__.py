"""
CarRacing-v3: :class:`FastCarRacing` (bit-identical frames, ~3.5x the steps/s; registered with Gymnasium as
``"sb3_worldmodel/CarRacingFast-v3"`` on import) and the factory every stage makes its envs with.
"""

from sb3_worldmodel.envs.actions import ACTION_MAPS, ClipBrakeActions, clip_brake_actions, map_actions
from sb3_worldmodel.envs.car_racing import (
    CAR_RACING_SOURCE_SHA256,
    DEFAULT_ENV_ID,
    FAST_ENV_ID,
    FAST_ENV_ID_QUALIFIED,
    STOCK_ENV_ID,
    VERIFIED_GYMNASIUM,
    FastCarRacing,
    car_racing_source_hash,
    fast_env_supported,
    resolve_env_id,
)
from sb3_worldmodel.envs.factory import env_id, make_car_racing, make_raw_env
from sb3_worldmodel.envs.repeat import ActionRepeat, repeat_actions
from sb3_worldmodel.envs.shaping import NoProgressTermination

__all__ = [
    "ACTION_MAPS",
    "ActionRepeat",
    "CAR_RACING_SOURCE_SHA256",
    "ClipBrakeActions",
    "DEFAULT_ENV_ID",
    "FAST_ENV_ID",
    "FAST_ENV_ID_QUALIFIED",
    "STOCK_ENV_ID",
    "VERIFIED_GYMNASIUM",
    "FastCarRacing",
    "NoProgressTermination",
    "car_racing_source_hash",
    "clip_brake_actions",
    "env_id",
    "fast_env_supported",
    "make_car_racing",
    "make_raw_env",
    "map_actions",
    "repeat_actions",
    "resolve_env_id",
]
