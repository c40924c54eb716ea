"""
The settings of ``sb3-wm train-vae`` and ``sb3-wm train-mdrnn``: :class:`VAETrainConfig` and
:class:`MDRNNTrainConfig`, over the :class:`TrainConfig` they share. They import no torch, so that the command line
reads their defaults (and the pipeline its presets) without it; :mod:`.loop`, :mod:`.vae` and :mod:`.mdrnn`, which
train with them, import them from here.
"""

from __future__ import annotations

from dataclasses import dataclass

from sb3_worldmodel.settings import Fraction, NonNegative, Positive, validate


@dataclass(kw_only=True)
class TrainConfig:
    """Settings the VAE's and the MDN-RNN's training share (keyword-only; each model adds its own)."""

    data: list[str]
    """Rollout folders written by ``sb3-wm collect``."""
    out: str
    """The best checkpoint (lowest validation loss); ``.last.pt``, ``.csv``, ``.tb/`` go beside it."""
    device: str = "auto"
    """Torch device: auto (CUDA when available), cpu, cuda, ..."""
    val_fraction: Fraction = 0.05
    """Fraction of whole rollouts held out for validation (the same split for the VAE and the MDN-RNN with the
    same seed); 0: none, the best epoch is by training loss."""
    seed: NonNegative[int] = 0
    """Seed of the initialisation, the shuffling, the z sampling and the train/validation split."""
    progress: bool = True
    """Progress bars and per-epoch lines."""
    tensorboard: bool = True
    """Write TensorBoard scalars."""

    def __post_init__(self) -> None:
        if isinstance(self.data, str):
            self.data = [self.data]


@dataclass
class VAETrainConfig(TrainConfig):
    """Settings of :func:`train_vae` (``sb3-wm train-vae``)."""

    epochs: Positive[int] = 10
    """Total epochs; a resumed run trains the remaining ones."""
    batch_size: Positive[int] = 100
    """Frames per batch."""
    lr: Positive[float] = 1e-4
    """Adam learning rate."""
    max_frames: Positive[int] | None = None
    """At most this many training frames per epoch (from random rollouts, new ones each epoch); None: all."""
    max_val_frames: Positive[int] | None = 10_000
    """At most this many validation frames (the same ones every epoch); None: all."""
    z_size: Positive[int] = 32
    """Latent size."""
    kl_tolerance: NonNegative[float] = 0.5
    """Free bits: the KL of each image is floored at kl_tolerance x z_size nats."""
    chunk_rollouts: Positive[int] = 16
    """Rollouts loaded and shuffled together (memory: about 12 MB per 1000-step rollout, twice with prefetch)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        validate(self, "train-vae")


@dataclass
class MDRNNTrainConfig(TrainConfig):
    """Settings of :func:`train_mdrnn` (``sb3-wm train-mdrnn``)."""

    vae: str
    """VAE checkpoint from ``sb3-wm train-vae``: encodes the frames and becomes part of the world model."""
    epochs: Positive[int] = 20
    """Total epochs; a resumed run trains the remaining ones."""
    seq_len: Positive[int] = 32
    """Steps per training sequence (the paper: 32)."""
    batch_size: Positive[int] = 16
    """Sequences per batch (the paper: 16)."""
    lr: Positive[float] = 1e-3
    """Adam learning rate."""
    max_sequences: Positive[int] | None = None
    """At most this many training sequences per epoch; None: all."""
    max_val_sequences: Positive[int] | None = 2_000
    """At most this many validation sequences (the same ones every epoch); None: all."""
    hidden_size: Positive[int] = 256
    """LSTM hidden size (h in the observation [z, h])."""
    n_gaussians: Positive[int] = 5
    """Mixture components of the MDN head."""
    reward_weight: NonNegative[float] = 1.0
    """Weight of the reward MSE in the loss."""
    done_weight: NonNegative[float] = 1.0
    """Weight of the done BCE in the loss."""
    max_grad_norm: Positive[float] | None = None
    """Clip the gradient norm to this; None: no clipping."""
    chunk_rollouts: Positive[int] = 64
    """Rollouts' latent series loaded and shuffled together (about 0.26 MB per 1000-step rollout)."""
    encode_batch_size: Positive[int] = 250
    """Frames per VAE forward pass when encoding the rollouts."""
    cache_dir: str | None = None
    """Where the latent series are cached (``latents-<VAE hash>/<data folder name>/``); None: beside each data
    folder when it is writable, else beside ``out``."""

    def __post_init__(self) -> None:
        super().__post_init__()
        validate(self, "train-mdrnn")
