"""
MDN-RNN training (``sb3-wm train-mdrnn``): rollouts encoded once by the VAE (a latent cache), then length-L
sequences through :class:`~.loop.EpochLoop`; the best epoch is written as a whole
:class:`~sb3_worldmodel.models.WorldModel` (VAE + MDRNN + preprocessing), what the wrappers load.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sb3_worldmodel.data.datasets import SequenceDataset, load_series, save_series
from sb3_worldmodel.data.preprocessing import Preprocessing
from sb3_worldmodel.data.rollouts import (
    CorruptRolloutError,
    Rollout,
    RolloutRef,
    SkipLog,
    open_rollout_dirs,
    split_rollouts,
)
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import check_output_dir, check_output_file, file_sha256, is_writable_dir
from sb3_worldmodel.models.checkpoint import load_checkpoint, save_checkpoint
from sb3_worldmodel.models.device import resolve_device
from sb3_worldmodel.models.mdrnn import MDRNN, MDRNNLoss, mdrnn_loss
from sb3_worldmodel.models.vae import ConvVAE, frames_to_tensor, load_vae
from sb3_worldmodel.models.world_model import WorldModel, WorldModelConfig
from sb3_worldmodel.training.configs import MDRNNTrainConfig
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


def latent_cache_dir(data_dir: str | os.PathLike, vae_sha256: str, cache_root: str | os.PathLike | None = None) -> Path:
    """
    Where the latent series of a rollout folder encoded by a VAE (named by its file's hash) are cached.

    :param cache_root: None: ``DATA/latents-<hash>/``; else ``cache_root/latents-<hash>/<data folder name>-<8 hex>/``
        (the hex digits tell apart data folders of the same name)
    """
    name = f"latents-{vae_sha256[:16]}"
    if cache_root is None:
        return Path(data_dir) / name
    import hashlib

    resolved = Path(data_dir).resolve()
    tag = hashlib.sha256(str(resolved).encode()).hexdigest()[:8]
    return Path(cache_root) / name / f"{resolved.name}-{tag}"


def cache_roots(data_dirs: list[str], cache_dir: str | None, out: str | os.PathLike) -> dict[Path, Path | None]:
    """
    The cache root of each data folder: ``cache_dir`` when given; else None (beside the data) for a writable
    data folder, and the folder of ``out`` for a read-only one.

    :raises UserError: ``cache_dir`` cannot be written
    """
    if cache_dir is not None:
        check_output_dir(cache_dir, f"cache_dir '{cache_dir}'")
        return {Path(d): Path(cache_dir) for d in data_dirs}
    beside_out = Path(out).parent
    return {Path(d): None if is_writable_dir(d) else beside_out for d in data_dirs}


def _series_fresh(path: Path, source: Path) -> bool:
    import zipfile

    if not (path.is_file() and zipfile.is_zipfile(path)):
        return False
    try:
        with np.load(path) as npz:
            return int(npz["source_size"]) == source.stat().st_size
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return False


@torch.no_grad()
def encode_rollouts(
    refs: list[RolloutRef],
    vae: ConvVAE,
    vae_sha256: str,
    device: torch.device | str = "cpu",
    batch_size: int = 250,
    skip_log: SkipLog | None = None,
    progress: bool = True,
    cache_roots: dict[Path, Path | None] | None = None,
) -> dict[Path, RolloutRef]:
    """
    Encode every rollout once into its (mu, logvar) series, cached in ``latents-<VAE hash>/`` beside it.

    A cached series is reused while the VAE file and the rollout file are unchanged; another VAE file
    gets another cache folder.

    :param refs: the rollouts
    :param vae: the VAE (in eval mode)
    :param vae_sha256: hash of the VAE's checkpoint file (names the cache)
    :param device: torch device of ``vae``
    :param batch_size: frames per forward pass
    :param skip_log: where unreadable rollout files are reported (they are left out)
    :param cache_roots: the cache root of each data folder (see :func:`cache_roots`; missing: beside the data)
    :return: the series file of each readable rollout, by rollout path
    """
    from tqdm.auto import tqdm

    skip_log = skip_log if skip_log is not None else SkipLog()
    series: dict[Path, RolloutRef] = {}
    todo = []
    for ref in refs:
        root = (cache_roots or {}).get(ref.path.parent)
        target = latent_cache_dir(ref.path.parent, vae_sha256, root) / ref.path.name
        if _series_fresh(target, ref.path):
            series[ref.path] = RolloutRef(target, ref.length)
        else:
            todo.append((ref, target))
    vae.eval()
    bar = tqdm(
        total=sum(ref.length + 1 for ref, _ in todo),
        desc="encode",
        unit="frame",
        disable=not progress,
        dynamic_ncols=True,
        leave=False,
    )
    try:
        for ref, target in todo:
            try:
                rollout = Rollout.load(ref.path)
            except CorruptRolloutError as exc:
                skip_log.skip(ref.path, str(exc))
                continue
            mus, logvars = [], []
            for begin in range(0, len(rollout.frames), batch_size):
                mu, logvar = vae.encode(frames_to_tensor(rollout.frames[begin : begin + batch_size], device))
                mus.append(mu.float().cpu().numpy())
                logvars.append(logvar.float().cpu().numpy())
                bar.update(len(mu))
            save_series(
                target,
                mu=np.concatenate(mus),
                logvar=np.concatenate(logvars),
                actions=rollout.actions.astype(np.float32, copy=False),
                rewards=rollout.rewards.astype(np.float32, copy=False),
                terminated=rollout.terminated,
                source_size=np.int64(ref.path.stat().st_size),
            )
            series[ref.path] = RolloutRef(target, rollout.length)
    finally:
        bar.close()
    return series


def _sample_z(mu: torch.Tensor, logvar: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
    return mu + eps * torch.exp(0.5 * logvar)


def _batch_losses(
    model: MDRNN,
    batch: dict[str, np.ndarray],
    device: torch.device,
    generator: torch.Generator,
    config: MDRNNTrainConfig,
) -> MDRNNLoss:
    def tensor(key: str) -> torch.Tensor:
        return torch.from_numpy(batch[key]).to(device, non_blocking=True)

    z = _sample_z(tensor("mu"), tensor("logvar"), generator)
    output, _ = model(z[:, :-1], tensor("actions"))
    return mdrnn_loss(output, z[:, 1:], tensor("rewards"), tensor("dones"), config.reward_weight, config.done_weight)


def _mdrnn_config(model: MDRNN) -> dict[str, int]:
    return {
        "z_size": model.z_size,
        "action_dim": model.action_dim,
        "hidden_size": model.hidden_size,
        "n_gaussians": model.n_gaussians,
    }


def train_mdrnn(config: MDRNNTrainConfig) -> TrainResult:
    """
    Train the MDN-RNN on the latent series of rollout folders and write the world model
    (``sb3-wm train-mdrnn``); running it again resumes.

    The rollouts are encoded once by the VAE (cached beside the data, see :func:`encode_rollouts`).
    Training sequences use z ~ N(mu, sigma^2), sampled afresh each epoch. Per epoch it reports training
    and validation GMM NLL, reward MSE and done BCE; the best epoch (by validation loss) is written to
    ``config.out`` as a complete :class:`~sb3_worldmodel.models.WorldModel` (VAE + MDRNN +
    preprocessing), every epoch to ``<out>.last.pt`` with the optimizer state.

    :param config: the settings
    :return: the checkpoints, the history and the best epoch
    :raises UserError: bad settings, data or VAE file
    :raises NonFiniteLossError: a NaN or infinite loss (the last good checkpoint stays)
    """
    device = resolve_device(config.device)
    check_output_file(config.out, f"out '{config.out}'")
    roots = cache_roots(list(config.data), config.cache_dir, config.out)
    skip_log = SkipLog()
    refs, preprocessing = open_rollout_dirs(config.data, skip_log)
    preprocessing_dict = dataclasses.asdict(preprocessing)
    vae, vae_content = _load_matching_vae(config.vae, preprocessing_dict, device)
    vae_sha = file_sha256(config.vae)
    train_refs, val_refs = split_rollouts(refs, config.val_fraction, config.seed)
    files = TrainingFiles.beside(config.out)

    series = encode_rollouts(refs, vae, vae_sha, device, config.encode_batch_size, skip_log, config.progress, roots)
    train_series = [series[ref.path] for ref in train_refs if ref.path in series]
    val_series = [series[ref.path] for ref in val_refs if ref.path in series]
    action_dim = _action_dim(train_series + val_series)

    torch.manual_seed(config.seed)
    model = MDRNN(vae.z_size, action_dim, config.hidden_size, config.n_gaussians).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    world_model = WorldModel(
        WorldModelConfig(
            vae.z_size, config.hidden_size, action_dim, config.n_gaussians, Preprocessing(**preprocessing_dict)
        )
    )
    world_model.vae.load_state_dict(vae.state_dict())
    loop = _epoch_loop(model, optimizer, world_model, config, files, vae_sha, preprocessing_dict, device)
    progress = _resume(files, config, vae_sha, model, optimizer, loop, device)
    train_set, val_set = _sequence_datasets(train_series, val_series, config, skip_log)
    vae_record = {
        "path": str(Path(config.vae).resolve()),
        "sha256": vae_sha,
        "provenance": vae_content.get("provenance", {}),
    }
    provenance = run_provenance(config, device, len(train_series), len(val_series), trained=True, vae=vae_record)

    def no_data() -> str:
        return f"data: no readable training sequences ({skip_log.summary() or 'too short'})"

    def no_val() -> str:
        return empty_validation(config.val_fraction, len(val_refs), skip_log.summary())

    has_val = bool(val_refs)
    if val_series and val_set.num_sequences() == 0:
        warnings.warn(
            f"seq_len {config.seq_len}: every validation rollout is shorter; the best epoch is chosen by training "
            "loss (use a smaller seq_len, or val_fraction 0)",
            stacklevel=2,
        )
        has_val = False
    progress = loop.run(train_set, val_set, has_val, config.epochs, progress, provenance, no_data, no_val)
    if skip_log.summary():
        loop.say(f"train-mdrnn: {skip_log.summary()}")
    return train_result(files, progress, len(skip_log))


def _load_matching_vae(path: str, preprocessing: dict[str, Any], device: torch.device) -> tuple[Any, dict[str, Any]]:
    """The VAE of ``path`` and its checkpoint content; it must have been trained on frames preprocessed so."""
    vae, content = load_vae(path, device)
    if content["preprocessing"] != preprocessing:
        raise UserError(
            f"vae '{path}': trained on frames preprocessed as {content['preprocessing']}, "
            f"the data folders hold {preprocessing}"
        )
    return vae, content


def _epoch_loop(
    model: MDRNN,
    optimizer: torch.optim.Optimizer,
    world_model: WorldModel,
    config: MDRNNTrainConfig,
    files: TrainingFiles,
    vae_sha: str,
    preprocessing: dict[str, Any],
    device: torch.device,
) -> EpochLoop:
    """The MDN-RNN's epochs: its losses on a batch of sequences; the best epoch saved as a whole world model."""

    def save_best(provenance: dict[str, Any]) -> None:
        world_model.mdrnn.load_state_dict(model.state_dict())
        world_model.save(files.best, provenance=provenance)

    def save_last(provenance: dict[str, Any], training: dict[str, Any]) -> None:
        payload = {
            "config": _mdrnn_config(model),
            "state_dict": model.state_dict(),
            "vae_sha256": vae_sha,
            "preprocessing": preprocessing,
            "provenance": provenance,
            "training": training,
        }
        save_checkpoint(files.last, "mdrnn", payload)

    return EpochLoop(
        name="mdrnn",
        model=model,
        optimizer=optimizer,
        losses=lambda batch, generator: _batch_losses(model, batch, device, generator, config),
        loss_names=("gmm", "reward", "done"),
        batch_len=lambda batch: len(batch["actions"]),
        unit="sequences",
        files=files,
        save_best=save_best,
        save_last=save_last,
        device=device,
        seed=config.seed,
        max_grad_norm=config.max_grad_norm,
        hint="try a lower lr or max_grad_norm",
        precision=3,
        progress=config.progress,
        tensorboard=config.tensorboard,
    )


def _resume(
    files: TrainingFiles,
    config: MDRNNTrainConfig,
    vae_sha: str,
    model: MDRNN,
    optimizer: torch.optim.Optimizer,
    loop: EpochLoop,
    device: torch.device,
) -> Progress:
    """The progress of the run in ``<out>.last.pt`` restored into ``model`` and ``optimizer`` (none: a new run, or
    a VAE changed since)."""
    if not files.last.exists():
        return Progress()
    content = load_checkpoint(files.last, "mdrnn", device)
    if content.get("vae_sha256") != vae_sha:
        loop.say(f"train-mdrnn: the VAE changed since {files.last} was written; training from scratch")
        return Progress()
    if content.get("config") != _mdrnn_config(model):
        raise UserError(
            f"out '{config.out}': its run ({files.last}) has sizes {content.get('config')}, these settings "
            f"give {_mdrnn_config(model)}; choose another out or delete {files.last}"
        )
    return restore_training(content, model, optimizer, config.lr, config.epochs, f"train-mdrnn: {files.last}", loop.say)


def _sequence_datasets(
    train_series: list[RolloutRef], val_series: list[RolloutRef], config: MDRNNTrainConfig, skip_log: SkipLog
) -> tuple[SequenceDataset, SequenceDataset]:
    """The shuffled training sequences and the validation sequences, in batches."""
    train_set = SequenceDataset(
        train_series,
        config.seq_len,
        config.batch_size,
        shuffle=True,
        chunk_rollouts=config.chunk_rollouts,
        max_sequences=config.max_sequences,
        seed=config.seed,
        skip_log=skip_log,
    )
    val_set = SequenceDataset(
        val_series,
        config.seq_len,
        config.batch_size,
        shuffle=False,
        chunk_rollouts=config.chunk_rollouts,
        max_sequences=config.max_val_sequences,
        skip_log=skip_log,
    )
    if train_set.num_sequences() == 0:
        raise UserError(
            f"seq_len {config.seq_len}: no training rollout has that many steps "
            f"(longest: {max((r.length for r in train_series), default=0)}); use a smaller seq_len"
        )
    return train_set, val_set


def _action_dim(series: list[RolloutRef]) -> int:
    for ref in series:
        try:
            return int(load_series(ref.path)["actions"].shape[1])
        except CorruptRolloutError:
            continue
    return 3
