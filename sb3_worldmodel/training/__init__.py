"""
Training the World Model: one epoch loop (:mod:`.loop`) that the VAE (:mod:`.vae`, ``sb3-wm train-vae``) and the
MDN-RNN (:mod:`.mdrnn`, ``sb3-wm train-mdrnn``) share.
"""

from sb3_worldmodel.training.loop import EpochLoop, TrainingFiles, TrainResult
from sb3_worldmodel.training.mdrnn import MDRNNTrainConfig, encode_rollouts, latent_cache_dir, train_mdrnn
from sb3_worldmodel.training.vae import VAETrainConfig, save_reconstruction_grid, train_vae

__all__ = [
    "EpochLoop",
    "MDRNNTrainConfig",
    "TrainResult",
    "TrainingFiles",
    "VAETrainConfig",
    "encode_rollouts",
    "latent_cache_dir",
    "save_reconstruction_grid",
    "train_mdrnn",
    "train_vae",
]
