"""sb3-worldmodel: World Models (VAE + MDN-RNN) as Gymnasium wrappers for Stable-Baselines3 agents."""

from sb3_worldmodel._version import __version__
from sb3_worldmodel.data.preprocessing import Preprocessing
from sb3_worldmodel.dream import WorldModelDreamEnv, WorldModelDreamVecEnv
from sb3_worldmodel.envs import make_car_racing  # importing envs registers sb3_worldmodel/CarRacingFast-v3
from sb3_worldmodel.errors import CheckpointError, UserError
from sb3_worldmodel.models.mdrnn import MDRNN, gmm_nll, mdrnn_loss
from sb3_worldmodel.models.vae import ConvVAE, vae_loss
from sb3_worldmodel.models.world_model import WorldModel, WorldModelConfig, init_world_model
from sb3_worldmodel.wrappers import VecWorldModel, WorldModelObsWrapper

__all__ = [
    "MDRNN",
    "CheckpointError",
    "ConvVAE",
    "Preprocessing",
    "UserError",
    "WorldModel",
    "WorldModelConfig",
    "WorldModelDreamEnv",
    "WorldModelDreamVecEnv",
    "VecWorldModel",
    "WorldModelObsWrapper",
    "__version__",
    "gmm_nll",
    "init_world_model",
    "make_car_racing",
    "mdrnn_loss",
    "vae_loss",
]
