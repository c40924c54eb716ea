"""The World Model: a frozen VAE + MDN-RNN with the frame preprocessing it was trained with."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from sb3_worldmodel.data.preprocessing import Preprocessing
from sb3_worldmodel.errors import CheckpointError
from sb3_worldmodel.models.checkpoint import load_checkpoint, save_checkpoint
from sb3_worldmodel.models.defaults import INIT_SEED
from sb3_worldmodel.models.mdrnn import MDRNN, LSTMState
from sb3_worldmodel.models.vae import ConvVAE, frames_to_tensor


@dataclass
class WorldModelConfig:
    """Sizes of a World Model. Everything needed to rebuild it before loading its weights."""

    z_size: int = 32
    """VAE latent size (z in the observation [z, h])."""
    hidden_size: int = 256
    """LSTM hidden size (h in the observation [z, h])."""
    action_dim: int = 3
    """Env action size: CarRacing's [steer, gas, brake]."""
    n_gaussians: int = 5
    """Mixture components of the MDN head."""
    preprocessing: Preprocessing = field(default_factory=Preprocessing)
    """Frame preprocessing applied before the VAE."""

    @property
    def obs_size(self) -> int:
        """Size of the wrapper's observation [z, h]."""
        return self.z_size + self.hidden_size

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> WorldModelConfig:
        data = dict(data)
        data["preprocessing"] = Preprocessing(**data.get("preprocessing", {}))
        return cls(**data)


class WorldModel(nn.Module):
    """
    VAE + MDRNN + preprocessing: the frozen feature extractor of the World Models agents.

    :param config: sizes and preprocessing
    """

    def __init__(self, config: WorldModelConfig | None = None) -> None:
        super().__init__()
        self.config = config or WorldModelConfig()
        self.vae = ConvVAE(self.config.z_size)
        self.mdrnn = MDRNN(self.config.z_size, self.config.action_dim, self.config.hidden_size, self.config.n_gaussians)
        self.provenance: dict[str, Any] = {}
        self.eval()

    @property
    def device(self) -> torch.device:
        return self.mdrnn.head.weight.device

    @torch.no_grad()
    def encode(
        self, frames: np.ndarray, sample: bool = False, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """
        Raw env frames -> latents.

        :param frames: uint8 frames (N, H, W, 3) straight from the env (preprocessed here)
        :param sample: draw z ~ N(mu, sigma^2) instead of returning the mean
        :param generator: random generator for ``sample=True``
        :return: z (N, z_size)
        """
        x = frames_to_tensor(self.config.preprocessing(frames), self.device)
        mu, logvar = self.vae.encode(x)
        return self.vae.reparameterize(mu, logvar, generator) if sample else mu

    def initial_state(self, batch_size: int = 1) -> LSTMState:
        """h_0 = c_0 = 0."""
        return self.mdrnn.initial_state(batch_size, self.device)

    @torch.no_grad()
    def step(self, z: torch.Tensor, action: torch.Tensor | np.ndarray, state: LSTMState) -> LSTMState:
        """(z_t, a_t, (h_t, c_t)) -> (h_{t+1}, c_{t+1}); batched over the first dimension."""
        action = torch.as_tensor(action, dtype=torch.float32, device=self.device).reshape(z.shape[0], -1)
        return self.mdrnn.step(z, action, state)

    def save(self, path: str | os.PathLike, provenance: dict[str, Any] | None = None, half: bool = False) -> None:
        """
        Write the whole model (config, weights, provenance) to one file, atomically.

        :param half: store the weights as float16 (half the size, e.g. for shipping); they load back into
            float32 modules, so observations differ by the rounding (about 1e-3 in z): score agents again on it
        """
        if provenance is not None:
            self.provenance = dict(provenance)

        def weights(module: torch.nn.Module) -> dict[str, torch.Tensor]:
            state = module.state_dict()
            return {k: v.half() if half and v.is_floating_point() else v for k, v in state.items()}

        save_checkpoint(
            path,
            "world_model",
            {
                "config": self.config.to_dict(),
                "vae": weights(self.vae),
                "mdrnn": weights(self.mdrnn),
                "provenance": {**self.provenance, **({"stored_as": "float16"} if half else {})},
            },
        )

    @classmethod
    def load(cls, path: str | os.PathLike, device: torch.device | str = "cpu") -> WorldModel:
        """
        Load a checkpoint written by :meth:`save`.

        :raises CheckpointError: missing, foreign, truncated, newer-version or shape-mismatched file
        """
        content = load_checkpoint(path, "world_model", device)
        try:
            model = cls(WorldModelConfig.from_dict(content["config"]))
            model.vae.load_state_dict(content["vae"])
            model.mdrnn.load_state_dict(content["mdrnn"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            reason = str(exc).strip().splitlines()
            reason = " ".join(line.strip() for line in reason[:2]) if reason else type(exc).__name__
            raise CheckpointError(
                f"world-model checkpoint '{path}': weights do not match its config ({reason})"
            ) from exc
        model.provenance = dict(content.get("provenance", {}))
        return model.to(device).eval()


def init_world_model(seed: int = INIT_SEED, config: WorldModelConfig | None = None) -> WorldModel:
    """An untrained (randomly initialised) world model: Experiment 1's baseline and the tests' fixture."""
    torch.manual_seed(seed)
    model = WorldModel(config)
    model.provenance = {"trained": False, "seed": seed}
    return model
