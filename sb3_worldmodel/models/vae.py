"""Convolutional VAE of Ha & Schmidhuber (2018): 64x64x3 frames <-> a 32-d latent z."""

from __future__ import annotations

import os
from typing import Any

import torch
from torch import nn

from sb3_worldmodel.errors import CheckpointError
from sb3_worldmodel.models.checkpoint import load_checkpoint


def encoder_layers(in_channels: int = 3) -> nn.Sequential:
    """The VAE encoder's 4 conv layers (32, 64, 128, 256 channels, kernel 4, stride 2, ReLU), flattened:
    1024 features for a 64x64 image. The pixel baselines' CNN reuses them."""
    return nn.Sequential(
        nn.Conv2d(in_channels, 32, 4, stride=2),
        nn.ReLU(),
        nn.Conv2d(32, 64, 4, stride=2),
        nn.ReLU(),
        nn.Conv2d(64, 128, 4, stride=2),
        nn.ReLU(),
        nn.Conv2d(128, 256, 4, stride=2),
        nn.ReLU(),
        nn.Flatten(),
    )


class ConvVAE(nn.Module):
    """
    The World Models VAE.

    Encoder: 4 conv layers (32, 64, 128, 256 channels, kernel 4, stride 2, ReLU) -> 1024 -> mu, logvar.
    Decoder: Linear(z -> 1024) -> 4 transposed convs (128 k5, 64 k5, 32 k6, 3 k6, stride 2) -> sigmoid.

    :param z_size: size of the latent vector
    :param in_channels: image channels (3 for RGB frames)
    """

    def __init__(self, z_size: int = 32, in_channels: int = 3) -> None:
        super().__init__()
        self.z_size = z_size
        self.in_channels = in_channels
        self.encoder = encoder_layers(in_channels)
        self.fc_mu = nn.Linear(1024, z_size)
        self.fc_logvar = nn.Linear(1024, z_size)
        self.fc_decode = nn.Linear(z_size, 1024)
        self.decoder = nn.Sequential(
            nn.ConvTranspose2d(1024, 128, 5, stride=2),
            nn.ReLU(),
            nn.ConvTranspose2d(128, 64, 5, stride=2),
            nn.ReLU(),
            nn.ConvTranspose2d(64, 32, 6, stride=2),
            nn.ReLU(),
            nn.ConvTranspose2d(32, in_channels, 6, stride=2),
            nn.Sigmoid(),
        )

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """
        :param x: images (N, C, 64, 64) in [0, 1]
        :return: mu and logvar, each (N, z_size)
        """
        features = self.encoder(x)
        return self.fc_mu(features), self.fc_logvar(features)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """:return: reconstructions (N, C, 64, 64) in [0, 1]"""
        return self.decoder(self.fc_decode(z).view(-1, 1024, 1, 1))

    @staticmethod
    def reparameterize(mu: torch.Tensor, logvar: torch.Tensor, generator: torch.Generator | None = None):
        """Sample z ~ N(mu, exp(logvar)) with the reparameterization trick."""
        eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
        return mu + eps * torch.exp(0.5 * logvar)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:return: reconstruction, mu, logvar"""
        mu, logvar = self.encode(x)
        return self.decode(self.reparameterize(mu, logvar)), mu, logvar


def vae_loss(
    recon: torch.Tensor, x: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor, kl_tolerance: float = 0.5
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """
    Per-image summed squared error plus KL divergence with free bits, both averaged over the batch.

    The KL of each image is floored at ``kl_tolerance * z_size`` (Ha & Schmidhuber's free bits), so the
    encoder is not pushed to encode less than that many nats.

    :return: total loss, reconstruction loss, KL loss
    """
    reconstruction = (recon - x).pow(2).flatten(1).sum(dim=1).mean()
    kl = -0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(dim=1)
    kl = torch.clamp(kl, min=kl_tolerance * mu.shape[1]).mean()
    return reconstruction + kl, reconstruction, kl


def frames_to_tensor(frames, device: torch.device | str = "cpu") -> torch.Tensor:
    """uint8 frames (N, H, W, C) as a numpy array or tensor -> float tensor (N, C, H, W) in [0, 1]."""
    tensor = torch.as_tensor(frames, device=device)
    return tensor.permute(0, 3, 1, 2).float().div_(255.0)


def load_vae(path: str | os.PathLike, device: torch.device | str = "cpu") -> tuple[ConvVAE, dict[str, Any]]:
    """
    Load a VAE checkpoint written by :func:`~sb3_worldmodel.training.vae.train_vae`.

    :return: the model (eval mode) and the checkpoint's content (config, preprocessing, provenance, ...)
    :raises CheckpointError: missing, foreign, truncated or shape-mismatched file
    """
    content = load_checkpoint(path, "vae", device)
    try:
        config = content["config"]
        model = ConvVAE(int(config["z_size"]), int(config.get("in_channels", 3)))
        model.load_state_dict(content["state_dict"])
        if not isinstance(content.get("preprocessing"), dict):
            raise KeyError("preprocessing")
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        reason = " ".join(str(exc).strip().splitlines()[:2]) or type(exc).__name__
        raise CheckpointError(f"vae checkpoint '{path}': weights do not match its config ({reason})") from exc
    return model.to(device).eval(), content
