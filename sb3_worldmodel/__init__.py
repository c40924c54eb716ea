"""sb3-worldmodel: World Models (VAE + MDN-RNN) as Gymnasium wrappers for Stable-Baselines3 agents."""

from sb3_worldmodel import envs  # noqa: F401  (registers sb3_worldmodel/CarRacingFast-v3 with Gymnasium)
from sb3_worldmodel._lazy import lazy_exports
from sb3_worldmodel._version import __version__

__getattr__, __dir__, _lazy_names = lazy_exports(
    __name__,
    {
        "sb3_worldmodel.data.preprocessing": ["Preprocessing"],
        "sb3_worldmodel.dream": ["WorldModelDreamEnv", "WorldModelDreamVecEnv"],
        "sb3_worldmodel.envs": ["make_car_racing"],
        "sb3_worldmodel.errors": ["CheckpointError", "UserError"],
        "sb3_worldmodel.models.mdrnn": ["MDRNN", "gmm_nll", "mdrnn_loss"],
        "sb3_worldmodel.models.vae": ["ConvVAE", "vae_loss"],
        "sb3_worldmodel.models.world_model": ["WorldModel", "WorldModelConfig", "init_world_model"],
        "sb3_worldmodel.wrappers": ["VecWorldModel", "WorldModelObsWrapper"],
    },
)
__all__ = [*_lazy_names, "__version__"]
