"""
The World Model's networks and their files: :class:`ConvVAE`, :class:`MDRNN`, :class:`WorldModel` (VAE + MDRNN +
preprocessing, what the wrappers load) and the one-file checkpoint format (:mod:`.checkpoint`).
"""

from sb3_worldmodel.models.checkpoint import load_checkpoint, save_checkpoint
from sb3_worldmodel.models.device import resolve_device
from sb3_worldmodel.models.mdrnn import MDRNN, LSTMState, MDRNNLoss, MDRNNOutput, gmm_nll, mdrnn_loss
from sb3_worldmodel.models.vae import ConvVAE, encoder_layers, frames_to_tensor, load_vae, vae_loss
from sb3_worldmodel.models.world_model import WorldModel, WorldModelConfig, init_world_model

__all__ = [
    "MDRNN",
    "ConvVAE",
    "LSTMState",
    "MDRNNLoss",
    "MDRNNOutput",
    "WorldModel",
    "WorldModelConfig",
    "encoder_layers",
    "frames_to_tensor",
    "gmm_nll",
    "init_world_model",
    "load_checkpoint",
    "load_vae",
    "mdrnn_loss",
    "resolve_device",
    "save_checkpoint",
    "vae_loss",
]
