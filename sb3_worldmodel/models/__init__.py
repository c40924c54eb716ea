"""
The World Model's networks and their files: :class:`ConvVAE`, :class:`MDRNN`, :class:`WorldModel` (VAE + MDRNN +
preprocessing, what the wrappers load) and the one-file checkpoint format (:mod:`.checkpoint`).
"""

from sb3_worldmodel._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "sb3_worldmodel.models.checkpoint": ["load_checkpoint", "save_checkpoint"],
        "sb3_worldmodel.models.device": ["resolve_device"],
        "sb3_worldmodel.models.mdrnn": ["MDRNN", "LSTMState", "MDRNNLoss", "MDRNNOutput", "gmm_nll", "mdrnn_loss"],
        "sb3_worldmodel.models.vae": ["ConvVAE", "encoder_layers", "frames_to_tensor", "load_vae", "vae_loss"],
        "sb3_worldmodel.models.world_model": ["WorldModel", "WorldModelConfig", "init_world_model"],
    },
)
