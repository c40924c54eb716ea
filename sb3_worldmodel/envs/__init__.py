"""
CarRacing-v3: :class:`FastCarRacing` (bit-identical frames, ~3.5x the steps/s; registered with Gymnasium as
``"sb3_worldmodel/CarRacingFast-v3"`` on import) and the factory every stage makes its envs with.
"""

from sb3_worldmodel._lazy import lazy_exports
from sb3_worldmodel.envs import registration  # noqa: F401  (registers the fast env)

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "sb3_worldmodel.envs.actions": [
            "ACTION_MAPS",
            "ClipBrakeActions",
            "NoBrakeActions",
            "clip_brake_actions",
            "map_actions",
            "no_brake_actions",
        ],
        "sb3_worldmodel.envs.car_racing": [
            "CAR_RACING_SOURCE_SHA256",
            "VERIFIED_GYMNASIUM",
            "FastCarRacing",
            "car_racing_source_hash",
            "fast_env_supported",
            "resolve_env_id",
        ],
        "sb3_worldmodel.envs.registration": ["DEFAULT_ENV_ID", "FAST_ENV_ID", "FAST_ENV_ID_QUALIFIED", "STOCK_ENV_ID"],
        "sb3_worldmodel.envs.factory": ["env_id", "make_car_racing", "make_raw_env"],
        "sb3_worldmodel.envs.repeat": ["ActionRepeat", "repeat_actions"],
        "sb3_worldmodel.envs.shaping": ["NoProgressTermination"],
    },
)
