"""
Training the World Model: one epoch loop (:mod:`.loop`) that the VAE (:mod:`.vae`, ``sb3-wm train-vae``) and the
MDN-RNN (:mod:`.mdrnn`, ``sb3-wm train-mdrnn``) share.
"""

from sb3_worldmodel._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "sb3_worldmodel.training.configs": ["MDRNNTrainConfig", "VAETrainConfig"],
        "sb3_worldmodel.training.loop": ["EpochLoop", "TrainingFiles", "TrainResult"],
        "sb3_worldmodel.training.mdrnn": ["encode_rollouts", "latent_cache_dir", "train_mdrnn"],
        "sb3_worldmodel.training.vae": ["save_reconstruction_grid", "train_vae"],
    },
)
