"""VAE training (``sb3-wm train-vae``): the frames of rollout folders through :class:`~.loop.EpochLoop`."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np
import torch

from sb3_worldmodel.data.datasets import FrameDataset
from sb3_worldmodel.data.rollouts import CorruptRolloutError, Rollout, SkipLog, open_rollout_dirs, split_rollouts
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import atomic_write, check_output_file
from sb3_worldmodel.models.checkpoint import save_checkpoint
from sb3_worldmodel.models.device import resolve_device
from sb3_worldmodel.models.vae import ConvVAE, frames_to_tensor, load_vae, vae_loss
from sb3_worldmodel.training.configs import VAETrainConfig
from sb3_worldmodel.training.loop import (
    EpochLoop,
    Progress,
    TrainingFiles,
    TrainResult,
    empty_validation,
    restore_training,
    run_provenance,
    train_result,
)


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
    device = resolve_device(config.device)
    check_output_file(config.out, f"out '{config.out}'")
    skip_log = SkipLog()
    refs, preprocessing = open_rollout_dirs(config.data, skip_log)
    train_refs, val_refs = split_rollouts(refs, config.val_fraction, config.seed)
    files = TrainingFiles.beside(config.out)
    preprocessing_dict = dataclasses.asdict(preprocessing)

    torch.manual_seed(config.seed)
    model = ConvVAE(config.z_size).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    loop = _epoch_loop(model, optimizer, config, files, preprocessing_dict, device)
    progress = _resume(files, config, preprocessing_dict, model, optimizer, loop, device)
    train_set, val_set = _frame_datasets(train_refs, val_refs, config, skip_log)
    preview = _preview_frames(val_refs or train_refs) if progress.done < config.epochs else None
    if preview is not None:
        loop.after_epoch = _grid_writer(model, preview, files, device)
    provenance = run_provenance(config, device, len(train_refs), len(val_refs))

    def no_data() -> str:
        return f"data: no readable training frames ({skip_log.summary() or 'empty rollouts'})"

    def no_val() -> str:
        return empty_validation(config.val_fraction, len(val_refs), skip_log.summary())

    progress = loop.run(train_set, val_set, bool(val_refs), config.epochs, progress, provenance, no_data, no_val)
    if skip_log.summary():
        loop.say(f"train-vae: {skip_log.summary()}")
    return train_result(files, progress, len(skip_log))


def _epoch_loop(
    model: ConvVAE,
    optimizer: torch.optim.Optimizer,
    config: VAETrainConfig,
    files: TrainingFiles,
    preprocessing: dict[str, Any],
    device: torch.device,
) -> EpochLoop:
    """The VAE's epochs: its losses on a batch of frames, and its two checkpoints."""

    def losses(frames: np.ndarray, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
        x = frames_to_tensor(frames, device)
        mu, logvar = model.encode(x)
        recon = model.decode(model.reparameterize(mu, logvar, generator))
        return vae_loss(recon, x, mu, logvar, config.kl_tolerance)

    def save_best(provenance: dict[str, Any]) -> None:
        save_checkpoint(files.best, "vae", _vae_payload(model, preprocessing, provenance))

    def save_last(provenance: dict[str, Any], training: dict[str, Any]) -> None:
        payload = _vae_payload(model, preprocessing, provenance)
        save_checkpoint(files.last, "vae", {**payload, "training": training})

    return EpochLoop(
        name="vae",
        model=model,
        optimizer=optimizer,
        losses=losses,
        loss_names=("recon", "kl"),
        batch_len=len,
        unit="frames",
        rate_name="images_per_s",
        files=files,
        save_best=save_best,
        save_last=save_last,
        device=device,
        seed=config.seed,
        progress=config.progress,
        tensorboard=config.tensorboard,
    )


def _resume(
    files: TrainingFiles,
    config: VAETrainConfig,
    preprocessing: dict[str, Any],
    model: ConvVAE,
    optimizer: torch.optim.Optimizer,
    loop: EpochLoop,
    device: torch.device,
) -> Progress:
    """The progress of the run in ``<out>.last.pt`` restored into ``model`` and ``optimizer`` (none: a new run)."""
    if not files.last.exists():
        return Progress()
    _, content = load_vae(files.last, device)
    if content["config"]["z_size"] != config.z_size or content["preprocessing"] != preprocessing:
        raise UserError(
            f"out '{config.out}': its run ({files.last}) has z_size {content['config']['z_size']} and "
            f"preprocessing {content['preprocessing']}, the data/settings give {config.z_size} and "
            f"{preprocessing}; choose another out or delete {files.last}"
        )
    return restore_training(content, model, optimizer, config.lr, config.epochs, f"train-vae: {files.last}", loop.say)


def _frame_datasets(
    train_refs: list, val_refs: list, config: VAETrainConfig, skip_log: SkipLog
) -> tuple[FrameDataset, FrameDataset]:
    """The shuffled training frames and the validation frames, in batches."""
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
    return train_set, val_set


def _grid_writer(model: ConvVAE, preview: np.ndarray, files: TrainingFiles, device: torch.device):
    """After each epoch: ``<out>.recon.png``, the preview frames above their reconstructions."""

    @torch.no_grad()
    def write_grid(epoch: int) -> None:
        model.eval()
        recon = model.decode(model.encode(frames_to_tensor(preview, device))[0])
        recon = (recon.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).cpu().numpy()
        save_reconstruction_grid(
            files.sibling(".recon.png"),
            preview,
            recon,
            f"epoch {epoch}: validation frames (top) and VAE reconstructions",
        )

    return write_grid
