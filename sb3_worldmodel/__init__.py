"""sb3-worldmodel: World Models (VAE + MDN-RNN) as Gymnasium wrappers for Stable-Baselines3 agents."""

__version__ = "0.1.0"

from sb3_worldmodel import envs  # noqa: E402,F401  (registers sb3_worldmodel/CarRacingFast-v3)
from sb3_worldmodel.envs import make_car_racing  # noqa: E402
from sb3_worldmodel.errors import CheckpointError, UserError  # noqa: E402
from sb3_worldmodel.mdrnn import MDRNN, gmm_nll, mdrnn_loss  # noqa: E402
from sb3_worldmodel.vae import ConvVAE, vae_loss  # noqa: E402
from sb3_worldmodel.world_model import Preprocessing, WorldModel, WorldModelConfig, init_world_model  # noqa: E402
from sb3_worldmodel.wrappers import VecWorldModel, WorldModelObsWrapper  # noqa: E402

__all__ = [
    "MDRNN",
    "CheckpointError",
    "ConvVAE",
    "Preprocessing",
    "UserError",
    "WorldModel",
    "WorldModelConfig",
    "VecWorldModel",
    "WorldModelObsWrapper",
    "__version__",
    "gmm_nll",
    "init_world_model",
    "make_car_racing",
    "mdrnn_loss",
    "vae_loss",
]
