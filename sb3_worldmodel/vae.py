"""Convolutional VAE of Ha & Schmidhuber (2018): 64x64x3 frames <-> a 32-d latent z."""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from sb3_worldmodel.checkpoint import atomic_write, load_checkpoint, save_checkpoint
from sb3_worldmodel.errors import CheckpointError, NonFiniteLossError, UserError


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


# --------------------------------------------------------------------------------------------------------------
# Training helpers shared with the MDRNN's training (sb3_worldmodel.mdrnn)
# --------------------------------------------------------------------------------------------------------------
def resolve_device(device: str | torch.device) -> torch.device:
    """
    ``"auto"`` -> CUDA when available, else CPU; any other name is checked.

    :raises UserError: an unknown device, or CUDA asked for but not available
    """
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise UserError(f"--device: {device!r} is not a torch device (try auto, cpu, cuda, cuda:1)") from exc
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"--device {device}: CUDA is not available on this machine (use auto or cpu)")
    return resolved


@dataclass(frozen=True)
class TrainingFiles:
    """The files a training run writes beside its checkpoint ``best`` (e.g. ``vae.pt``)."""

    best: Path
    """The best checkpoint (lowest validation loss): ``vae.pt``."""
    last: Path
    """The end of the last finished epoch, with the optimizer state, to resume from: ``vae.last.pt``."""
    csv: Path
    """Per-epoch losses: ``vae.csv``."""
    tensorboard: Path
    """TensorBoard event folder: ``vae.tb/``."""

    @classmethod
    def beside(cls, out: str | os.PathLike) -> TrainingFiles:
        out = Path(out)
        stem = out.name[: -len(out.suffix)] if out.suffix else out.name
        return cls(
            out,
            out.with_name(f"{stem}.last{out.suffix or '.pt'}"),
            out.with_name(f"{stem}.csv"),
            out.with_name(f"{stem}.tb"),
        )

    def sibling(self, suffix: str) -> Path:
        """Another file beside ``best``: ``vae.pt`` + ``.recon.png`` -> ``vae.recon.png``."""
        stem = self.best.name[: -len(self.best.suffix)] if self.best.suffix else self.best.name
        return self.best.with_name(stem + suffix)


def check_finite(
    value: float,
    what: str,
    epoch: int,
    batch: int,
    n_batches: int | None,
    files: TrainingFiles,
    last_epoch: int,
    hint: str,
) -> None:
    """
    :param what: "training" or "validation"
    :param batch: 1-based batch index (0: not in a batch, e.g. a whole validation pass)
    :raises NonFiniteLossError: ``value`` is NaN or infinite (the message names the epoch, batch and last checkpoint)
    """
    if math.isfinite(value):
        return
    where = f"epoch {epoch}"
    if batch:
        where += f", batch {batch}" + (f" of {n_batches}" if n_batches else "")
    kept = (
        f"the last good checkpoint '{files.last}' (epoch {last_epoch}) is kept"
        if last_epoch > 0
        else "no checkpoint was written yet"
    )
    raise NonFiniteLossError(f"{what} loss is {value} at {where}; stopped: {kept}; {hint}")


def restore_training(
    content: dict[str, Any],
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    lr: float,
    epochs: int,
    what: str,
    say: Callable[[str], Any],
) -> tuple[list[dict[str, Any]], float, int, int]:
    """
    Load a ``.last`` checkpoint's weights and optimizer state to resume training (the learning rate is the
    one asked for now).

    :param content: the checkpoint's content
    :param what: "command: path", for the messages
    :return: the loss history, best loss, best epoch and the number of epochs done
    """
    training = content.get("training") or {}
    model.load_state_dict(content["state_dict"])
    if "optimizer" in training:
        optimizer.load_state_dict(training["optimizer"])
    for group in optimizer.param_groups:
        group["lr"] = lr
    done = int(training.get("epoch", 0))
    say(f"{what}: resuming (epoch {done})")
    if done >= epochs:
        say(f"{what}: {done} epochs done already (--epochs {epochs}): nothing to train")
    history = list(training.get("history", []))
    return history, float(training.get("best_loss", math.inf)), int(training.get("best_epoch", 0)), done


def write_history_csv(path: Path, history: Sequence[dict[str, Any]]) -> None:
    """Rewrite the per-epoch CSV from the history (atomically, so it always matches the last checkpoint)."""
    if not history:
        return
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(history[0]))
    writer.writeheader()
    writer.writerows(history)
    atomic_write(path, lambda tmp: Path(tmp).write_text(buffer.getvalue()))


class ScalarLog:
    """TensorBoard scalars (``torch.utils.tensorboard``), or nothing when disabled."""

    def __init__(self, log_dir: Path | None, purge_step: int | None = None) -> None:
        self.writer = None
        if log_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(log_dir), purge_step=purge_step)

    def log(self, row: dict[str, Any], step: int) -> None:
        if self.writer is None:
            return
        for key, value in row.items():
            if key != "epoch" and isinstance(value, (int, float)) and math.isfinite(value):
                group, _, name = key.partition("_")
                self.writer.add_scalar(f"{group}/{name}" if name else key, value, step)
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def check_train_settings(**settings: Any) -> None:
    """:raises UserError: a setting that must be positive (or finite) is not (names the flag)"""
    for name, value in settings.items():
        flag = "--" + name.replace("_", "-")
        if value is None:
            continue
        if isinstance(value, float) and not (math.isfinite(value) and value > 0):
            raise UserError(f"{flag}: must be a positive finite number, got {value}")
        if isinstance(value, int) and value <= 0:
            raise UserError(f"{flag}: must be a positive integer, got {value}")


# --------------------------------------------------------------------------------------------------------------
# VAE training
# --------------------------------------------------------------------------------------------------------------
@dataclass
class VAETrainConfig:
    """Settings of :func:`train_vae` (``sb3-wm train-vae``)."""

    data: list[str]
    """Rollout folders written by ``sb3-wm collect``."""
    out: str
    """Best checkpoint (lowest validation loss); ``.last.pt``, ``.csv``, ``.tb/``, ``.recon.png`` go beside it."""
    epochs: int = 10
    """Total epochs; a resumed run trains the remaining ones."""
    batch_size: int = 100
    """Frames per batch."""
    lr: float = 1e-4
    """Adam learning rate."""
    device: str = "auto"
    """Torch device: auto (CUDA when available), cpu, cuda, ..."""
    val_fraction: float = 0.05
    """Fraction of rollouts (whole rollouts) held out for validation; 0: none, the best is by training loss."""
    max_frames: int | None = None
    """At most this many training frames per epoch (from random rollouts, new ones each epoch); None: all."""
    max_val_frames: int | None = 10_000
    """At most this many validation frames (the same ones every epoch); None: all."""
    seed: int = 0
    """Seed of the initialisation, the shuffling, the sampling and the train/validation split."""
    z_size: int = 32
    """Latent size."""
    kl_tolerance: float = 0.5
    """Free bits: the KL of each image is floored at kl_tolerance x z_size nats."""
    chunk_rollouts: int = 16
    """Rollouts loaded and shuffled together (memory: about 12 MB per 1000-step rollout, twice with prefetch)."""
    progress: bool = True
    """Progress bars and per-epoch lines."""
    tensorboard: bool = True
    """Write TensorBoard scalars."""


@dataclass
class TrainResult:
    """What a training run (:func:`train_vae`, ``train_mdrnn``) produced."""

    checkpoint: str
    """The best checkpoint."""
    last_checkpoint: str
    """The checkpoint of the last epoch (resume from it)."""
    epochs: int
    """Epochs trained in total (previous runs included)."""
    best_epoch: int
    """Epoch of the best checkpoint."""
    best_loss: float
    """Its validation loss (training loss without validation)."""
    history: list[dict[str, Any]] = field(default_factory=list)
    """Per-epoch losses and speed."""
    skipped_files: int = 0
    """Unreadable rollout files left out."""


def load_vae(path: str | os.PathLike, device: torch.device | str = "cpu") -> tuple[ConvVAE, dict[str, Any]]:
    """
    Load a VAE checkpoint written by :func:`train_vae`.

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


def save_reconstruction_grid(
    path: str | os.PathLike, frames: np.ndarray, reconstructions: np.ndarray, title: str = ""
) -> None:
    """
    Write a PNG: frames on the top row, their reconstructions below (atomically).

    :param frames: uint8 (N, H, W, 3)
    :param reconstructions: uint8 (N, H, W, 3)
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = len(frames)
    figure = Figure(figsize=(1.2 * n, 2.6), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.subplots(2, n, squeeze=False)
    for i in range(n):
        for row, images in enumerate((frames, reconstructions)):
            axes[row, i].imshow(images[i])
            axes[row, i].set_xticks([])
            axes[row, i].set_yticks([])
    axes[0, 0].set_ylabel("frame")
    axes[1, 0].set_ylabel("VAE")
    if title:
        figure.suptitle(title, fontsize=9)
    figure.tight_layout()
    atomic_write(path, lambda tmp: figure.savefig(tmp, format="png"))


def _preview_frames(refs, count: int = 8) -> np.ndarray | None:
    from sb3_worldmodel.data import CorruptRolloutError, Rollout

    for ref in refs:
        try:
            frames = Rollout.load(ref.path).frames
        except CorruptRolloutError:
            continue
        return frames[np.linspace(0, len(frames) - 1, count).round().astype(int)]
    return None


def _vae_payload(model: ConvVAE, preprocessing: dict[str, Any], provenance: dict[str, Any]) -> dict[str, Any]:
    return {
        "config": {"z_size": model.z_size, "in_channels": model.in_channels},
        "state_dict": model.state_dict(),
        "preprocessing": preprocessing,
        "provenance": provenance,
    }


@torch.no_grad()
def _evaluate_vae(model: ConvVAE, dataset, device: torch.device, kl_tolerance: float, seed: int) -> dict[str, float]:
    model.eval()
    generator = torch.Generator(device=device).manual_seed(seed)  # the same z samples every epoch
    totals = np.zeros(3)
    count = 0
    for frames in dataset.batches(0):
        x = frames_to_tensor(frames, device)
        mu, logvar = model.encode(x)
        recon = model.decode(model.reparameterize(mu, logvar, generator))
        losses = vae_loss(recon, x, mu, logvar, kl_tolerance)
        totals += np.array([loss.item() for loss in losses]) * len(x)
        count += len(x)
    if count == 0:
        return {"loss": math.nan, "recon": math.nan, "kl": math.nan}
    return dict(zip(("loss", "recon", "kl"), (totals / count).tolist(), strict=True))


def train_vae(config: VAETrainConfig) -> TrainResult:
    """
    Train the VAE on the frames of rollout folders (``sb3-wm train-vae``); running it again resumes.

    Each epoch trains on shuffled frames, then measures the loss on held-out rollouts. The best epoch (by
    validation loss) is kept in ``config.out``, every epoch in ``<out>.last.pt`` with the optimizer
    state; losses go to ``<out>.csv`` and TensorBoard (``<out>.tb/``), and ``<out>.recon.png`` shows
    validation frames beside their reconstructions.

    :param config: the settings
    :return: the checkpoints, the history and the best epoch
    :raises UserError: bad settings or data (missing, empty or foreign folders)
    :raises NonFiniteLossError: a NaN or infinite loss (the last good checkpoint stays)
    """
    from tqdm.auto import tqdm

    from sb3_worldmodel.data import FrameDataset, SkipLog, open_rollout_dirs, split_rollouts

    check_train_settings(
        epochs=config.epochs,
        batch_size=config.batch_size,
        lr=config.lr,
        max_frames=config.max_frames,
        max_val_frames=config.max_val_frames,
        z_size=config.z_size,
        chunk_rollouts=config.chunk_rollouts,
    )
    device = resolve_device(config.device)
    skip_log = SkipLog()
    refs, preprocessing = open_rollout_dirs(config.data, skip_log)
    train_refs, val_refs = split_rollouts(refs, config.val_fraction, config.seed)
    files = TrainingFiles.beside(config.out)
    preprocessing_dict = dataclasses.asdict(preprocessing)
    say = tqdm.write if config.progress else (lambda *_: None)

    torch.manual_seed(config.seed)
    model = ConvVAE(config.z_size).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    history: list[dict[str, Any]] = []
    best_loss, best_epoch, done = math.inf, 0, 0
    if files.last.exists():
        _, content = load_vae(files.last, device)
        if content["config"]["z_size"] != config.z_size or content["preprocessing"] != preprocessing_dict:
            raise UserError(
                f"--out '{config.out}': its run ({files.last}) has z_size {content['config']['z_size']} and "
                f"preprocessing {content['preprocessing']}, the data/settings give {config.z_size} and "
                f"{preprocessing_dict}; choose another --out or delete {files.last}"
            )
        history, best_loss, best_epoch, done = restore_training(
            content, model, optimizer, config.lr, config.epochs, f"train-vae: {files.last}", say
        )

    train_set = FrameDataset(
        train_refs,
        config.batch_size,
        shuffle=True,
        chunk_rollouts=config.chunk_rollouts,
        max_frames=config.max_frames,
        seed=config.seed,
        skip_log=skip_log,
    )
    val_set = FrameDataset(
        val_refs,
        config.batch_size,
        shuffle=False,
        chunk_rollouts=config.chunk_rollouts,
        max_frames=config.max_val_frames,
        skip_log=skip_log,
    )
    preview = _preview_frames(val_refs or train_refs) if done < config.epochs else None
    scalars = ScalarLog(files.tensorboard if config.tensorboard else None, purge_step=done + 1)
    provenance_base = {
        "data": [str(Path(d).resolve()) for d in ([config.data] if isinstance(config.data, str) else config.data)],
        "rollouts": {"train": len(train_refs), "val": len(val_refs)},
        "train_config": dataclasses.asdict(config),
        "device": str(device),
        "torch": str(torch.__version__),
    }
    try:
        for epoch in range(done + 1, config.epochs + 1):
            model.train()
            generator = torch.Generator(device=device).manual_seed(config.seed * 1_000_003 + epoch)
            totals, count, started = np.zeros(3), 0, time.perf_counter()
            n_batches = len(train_set)
            bar = tqdm(
                train_set.batches(epoch),
                total=n_batches,
                desc=f"vae {epoch}/{config.epochs}",
                unit="batch",
                disable=not config.progress,
                dynamic_ncols=True,
                leave=False,
            )
            for batch, frames in enumerate(bar, start=1):
                x = frames_to_tensor(frames, device)
                mu, logvar = model.encode(x)
                recon = model.decode(model.reparameterize(mu, logvar, generator))
                loss, recon_loss, kl = vae_loss(recon, x, mu, logvar, config.kl_tolerance)
                value = loss.item()
                check_finite(value, "training", epoch, batch, n_batches, files, done, "try a lower --lr")
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                totals += np.array([value, recon_loss.item(), kl.item()]) * len(x)
                count += len(x)
                if batch % 10 == 0:
                    bar.set_postfix(loss=f"{totals[0] / count:.1f}")
            bar.close()
            if count == 0:
                raise UserError(f"--data: no readable training frames ({skip_log.summary() or 'empty rollouts'})")
            seconds = time.perf_counter() - started
            val = _evaluate_vae(model, val_set, device, config.kl_tolerance, config.seed)
            check_finite(
                val["loss"] if val_refs else 0.0,
                "validation",
                epoch,
                0,
                None,
                files,
                done,
                "try a lower --lr",
            )
            train = totals / count
            row = {
                "epoch": epoch,
                "train_loss": float(train[0]),
                "train_recon": float(train[1]),
                "train_kl": float(train[2]),
                "val_loss": val["loss"],
                "val_recon": val["recon"],
                "val_kl": val["kl"],
                "train_frames": count,
                "seconds": round(seconds, 3),
                "images_per_s": round(count / seconds, 1),
            }
            history.append(row)
            score = row["val_loss"] if val_refs else row["train_loss"]
            provenance = {**provenance_base, "epoch": epoch, "history": history}
            if score < best_loss:
                best_loss, best_epoch = score, epoch
                save_checkpoint(
                    files.best, "vae", _vae_payload(model, preprocessing_dict, {**provenance, "best_epoch": epoch})
                )
            payload = _vae_payload(model, preprocessing_dict, {**provenance, "best_epoch": best_epoch})
            payload["training"] = {
                "optimizer": optimizer.state_dict(),
                "epoch": epoch,
                "history": history,
                "best_loss": best_loss,
                "best_epoch": best_epoch,
            }
            save_checkpoint(files.last, "vae", payload)
            done = epoch
            write_history_csv(files.csv, history)
            scalars.log(row, epoch)
            if preview is not None:
                with torch.no_grad():
                    model.eval()
                    x = frames_to_tensor(preview, device)
                    recon = model.decode(model.encode(x)[0])
                    recon = (recon.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).cpu().numpy()
                save_reconstruction_grid(
                    files.sibling(".recon.png"),
                    preview,
                    recon,
                    f"epoch {epoch}: validation frames (top) and VAE reconstructions",
                )
            say(
                f"vae epoch {epoch}/{config.epochs}: train {row['train_loss']:.2f} (recon {row['train_recon']:.2f}, "
                f"kl {row['train_kl']:.2f}), val {row['val_loss']:.2f}, {row['images_per_s']:.0f} images/s"
                + (" *best*" if best_epoch == epoch else "")
            )
    finally:
        scalars.close()
    if skip_log.summary():
        say(f"train-vae: {skip_log.summary()}")
    return TrainResult(str(files.best), str(files.last), done, best_epoch, best_loss, history, len(skip_log))


# --------------------------------------------------------------------------------------------------------------
# Benchmarks
# --------------------------------------------------------------------------------------------------------------
def _vae_step(model: ConvVAE, optimizer: torch.optim.Optimizer, x: torch.Tensor) -> None:
    mu, logvar = model.encode(x)
    loss = vae_loss(model.decode(model.reparameterize(mu, logvar)), x, mu, logvar)[0]
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    loss.item()


def bench_vae_training(
    data_dir: str | os.PathLike | None = None,
    batches: int = 30,
    batch_size: int = 100,
    device: str = "auto",
    warmup: int = 3,
) -> dict[str, float]:
    """
    VAE training images/s through the data pipeline (:class:`~sb3_worldmodel.data.FrameDataset` over a
    rollout folder) against the same model's forward+backward+step on random tensors already in memory.

    :param data_dir: a rollout folder; None: collect 8 Brownian rollouts of 150 steps into a temporary one
    :param batches: timed batches of each kind
    :param batch_size: frames per batch
    :param device: torch device
    :param warmup: untimed batches first
    :return: ``raw_images_per_s``, ``pipeline_images_per_s``, ``loader_images_per_s`` (loading alone),
        ``pipeline_overhead`` (1 - pipeline / raw)
    """
    from sb3_worldmodel.data import CollectConfig, FrameDataset, collect_rollouts, open_rollout_dirs

    resolved = resolve_device(device)
    with tempfile.TemporaryDirectory(prefix="sb3wm-bench-vae-") as tmp:
        if data_dir is None:
            data_dir = Path(tmp) / "rollouts"
            collect_rollouts(CollectConfig(str(data_dir), rollouts=8, workers=1, max_steps=150, progress=False))
        refs, _ = open_rollout_dirs(data_dir)
        needed = (batches + warmup) * batch_size
        dataset = FrameDataset(refs, batch_size, max_frames=needed)
        if dataset.num_frames() < needed:
            raise UserError(f"bench: '{data_dir}' holds {dataset.num_frames()} frames, {needed} needed")

        def sync() -> None:
            if resolved.type == "cuda":
                torch.cuda.synchronize()

        torch.manual_seed(0)
        model = ConvVAE().to(resolved).train()
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
        random_frames = np.random.default_rng(0).integers(0, 256, (batch_size, 64, 64, 3), dtype=np.uint8)
        for _ in range(warmup):
            _vae_step(model, optimizer, frames_to_tensor(random_frames, resolved))
        sync()
        start = time.perf_counter()
        for _ in range(batches):
            _vae_step(model, optimizer, frames_to_tensor(random_frames, resolved))
        sync()
        raw = batches * batch_size / (time.perf_counter() - start)

        start, seen = time.perf_counter(), 0
        for frames in dataset.batches(1):
            seen += len(frames)
        loader = seen / (time.perf_counter() - start)

        seen = 0
        for index, frames in enumerate(dataset.batches(2)):
            if index == warmup:
                sync()
                start, seen = time.perf_counter(), 0
            _vae_step(model, optimizer, frames_to_tensor(frames, resolved))
            seen += len(frames)
        sync()
        pipeline = seen / (time.perf_counter() - start)
    return {
        "device": str(resolved),
        "raw_images_per_s": raw,
        "pipeline_images_per_s": pipeline,
        "loader_images_per_s": loader,
        "pipeline_overhead": 1 - pipeline / raw,
    }


def peak_rss_of_command(argv: Sequence[str]) -> tuple[int, float]:
    """
    Run a command and measure it.

    :return: its peak resident memory in bytes (``ru_maxrss`` of the process, Linux) and its wall time in s
    :raises RuntimeError: the command failed
    """
    start = time.perf_counter()
    process = subprocess.Popen(list(argv), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(process.pid, 0)
    process.returncode = os.waitstatus_to_exitcode(status)
    stderr = process.stderr.read().decode(errors="replace") if process.stderr else ""
    if process.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({process.returncode}): {stderr[-2000:]}")
    return usage.ru_maxrss * 1024, time.perf_counter() - start


def bench_vae_memory(
    data_dirs: Sequence[str | os.PathLike], epochs: int = 1, batch_size: int = 100, device: str = "cpu"
) -> list[dict[str, float]]:
    """
    Peak memory of ``sb3-wm train-vae`` (a subprocess each) on each rollout folder: flat when the data
    pipeline streams.

    :return: per folder: ``rollouts``, ``frames``, ``peak_rss_mb``, ``seconds``
    """
    from sb3_worldmodel.data import open_rollout_dirs

    results = []
    with tempfile.TemporaryDirectory(prefix="sb3wm-bench-mem-") as tmp:
        for i, data_dir in enumerate(data_dirs):
            refs, _ = open_rollout_dirs(data_dir)
            argv = [
                sys.executable,
                "-m",
                "sb3_worldmodel.cli",
                "train-vae",
                "--data",
                str(data_dir),
                "--out",
                str(Path(tmp) / f"vae{i}.pt"),
                "--epochs",
                str(epochs),
                "--batch-size",
                str(batch_size),
                "--device",
                device,
                "--no-progress",
            ]
            rss, seconds = peak_rss_of_command(argv)
            results.append(
                {
                    "rollouts": len(refs),
                    "frames": sum(r.length + 1 for r in refs),
                    "peak_rss_mb": rss / 2**20,
                    "seconds": seconds,
                }
            )
    return results


__all__ = [
    "ConvVAE",
    "TrainResult",
    "TrainingFiles",
    "VAETrainConfig",
    "bench_vae_memory",
    "bench_vae_training",
    "frames_to_tensor",
    "load_vae",
    "resolve_device",
    "save_reconstruction_grid",
    "train_vae",
    "vae_loss",
]
