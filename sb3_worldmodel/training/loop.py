"""
The one epoch loop that trains the VAE and the MDN-RNN: seeding, progress, finiteness checks, best and last
checkpoints, the per-epoch CSV and TensorBoard, and resuming from the last checkpoint.

A model's training module says only what differs: how a batch becomes losses (:attr:`EpochLoop.losses`) and how
its checkpoints are written (:attr:`EpochLoop.save_best`, :attr:`EpochLoop.save_last`).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from sb3_worldmodel.errors import NonFiniteLossError, UserError
from sb3_worldmodel.files import atomic_write
from sb3_worldmodel.training.configs import TrainConfig  # noqa: F401  (re-exported: it was defined here)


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


@dataclass
class TrainResult:
    """What a training run (``train_vae``, ``train_mdrnn``) produced."""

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


def train_result(files: TrainingFiles, progress: Progress, skipped_files: int) -> TrainResult:
    """The :class:`TrainResult` of a finished run."""
    return TrainResult(
        str(files.best),
        str(files.last),
        progress.done,
        progress.best_epoch,
        progress.best_loss,
        progress.history,
        skipped_files,
    )


def run_provenance(config: Any, device: torch.device, train: int, val: int, **extra: Any) -> dict[str, Any]:
    """What a checkpoint records of the run that wrote it: its data, rollouts, settings and torch."""
    return {
        **extra,
        "data": [str(Path(d).resolve()) for d in config.data],
        "rollouts": {"train": train, "val": val},
        "train_config": dataclasses.asdict(config),
        "device": str(device),
        "torch": str(torch.__version__),
        "torch_threads": torch.get_num_threads(),  # the weights are bit-reproducible for a seed at equal threads
    }


def empty_validation(val_fraction: float, val_rollouts: int, skipped: str) -> str:
    """The error of a run whose validation rollouts were all skipped."""
    return (
        f"val_fraction {val_fraction}: the validation split is empty, all {val_rollouts} validation "
        f"rollout(s) were skipped ({skipped}); add rollouts or use val_fraction 0"
    )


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


class BatchSource(Protocol):
    """A dataset of :mod:`sb3_worldmodel.data.datasets`: batches for an epoch, and how many there are."""

    def batches(self, epoch: int = 0) -> Iterable[Any]: ...

    def __len__(self) -> int: ...


@dataclass
class Progress:
    """Where a run stands: restored from the last checkpoint on resume, updated after every epoch."""

    done: int = 0
    """Epochs finished."""
    best_loss: float = math.inf
    """Best epoch's score (validation loss; training loss without validation)."""
    best_epoch: int = 0
    """Epoch of the best checkpoint."""
    history: list[dict[str, Any]] = field(default_factory=list)
    """One row per finished epoch (the CSV's rows)."""

    def training_state(self, optimizer: torch.optim.Optimizer) -> dict[str, Any]:
        """What a ``.last`` checkpoint stores to resume from."""
        return {
            "optimizer": optimizer.state_dict(),
            "epoch": self.done,
            "history": self.history,
            "best_loss": self.best_loss,
            "best_epoch": self.best_epoch,
        }


def restore_training(
    content: dict[str, Any],
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    lr: float,
    epochs: int,
    what: str,
    say: Callable[[str], Any],
) -> Progress:
    """
    Load a ``.last`` checkpoint's weights and optimizer state to resume training (the learning rate is the
    one asked for now).

    :param content: the checkpoint's content
    :param what: "command: path", for the messages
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
        say(f"{what}: {done} epochs done already (epochs {epochs}): nothing to train")
    return Progress(
        done,
        float(training.get("best_loss", math.inf)),
        int(training.get("best_epoch", 0)),
        list(training.get("history", [])),
    )


@dataclass
class EpochLoop:
    """
    Trains ``model`` for the epochs not done yet. Each epoch: shuffled training batches (a progress bar), a NaN
    check per batch, then the validation loss; the best epoch goes to ``save_best``, every epoch to ``save_last``,
    the CSV and TensorBoard.
    """

    name: str
    """Short name in progress bars and messages: "vae", "mdrnn"."""
    model: nn.Module
    """The network being trained."""
    optimizer: torch.optim.Optimizer
    """Its optimizer (restored on resume)."""
    losses: Callable[[Any, torch.Generator], Sequence[torch.Tensor]]
    """A batch and the epoch's generator -> losses, the total first (e.g. loss, recon, kl)."""
    loss_names: Sequence[str]
    """Names of the losses after the total ("recon", "kl"): CSV columns ``train_recon``, ``val_recon``, ..."""
    batch_len: Callable[[Any], int]
    """Items (frames, sequences) in a batch."""
    unit: str
    """What an item is, plural: "frames" or "sequences" (columns ``train_frames``, ``frames_per_s``)."""
    files: TrainingFiles
    """Where the checkpoints, CSV and TensorBoard events go."""
    save_best: Callable[[dict[str, Any]], None]
    """Write the best checkpoint, given the provenance of its epoch."""
    save_last: Callable[[dict[str, Any], dict[str, Any]], None]
    """Write the last checkpoint, given the provenance and :meth:`Progress.training_state`."""
    device: torch.device
    """Where the model is."""
    seed: int = 0
    """Seed of the per-epoch generators (z samples)."""
    max_grad_norm: float | None = None
    """Clip the gradient norm to this; None: no clipping."""
    hint: str = "try a lower lr"
    """What the NaN error suggests."""
    precision: int = 2
    """Decimals of the per-epoch line."""
    rate_name: str = ""
    """Column of the items per second (default ``<unit>_per_s``)."""
    after_epoch: Callable[[int], None] | None = None
    """Called after each epoch's checkpoints (the VAE's reconstruction grid)."""
    progress: bool = True
    """Progress bars and per-epoch lines."""
    tensorboard: bool = True
    """Write TensorBoard scalars."""

    def say(self, text: str) -> None:
        if self.progress:
            from tqdm.auto import tqdm

            tqdm.write(text)

    def evaluate(self, dataset: BatchSource) -> dict[str, float]:
        """Mean losses over a dataset, with the same z samples every epoch (NaN when it yields nothing)."""
        return self._evaluate(dataset)[0]

    @torch.no_grad()
    def _evaluate(self, dataset: BatchSource) -> tuple[dict[str, float], int]:
        self.model.eval()
        generator = torch.Generator(device=self.device).manual_seed(self.seed)
        names = ("loss", *self.loss_names)
        totals, count = np.zeros(len(names)), 0
        for batch in dataset.batches(0):
            losses = self.losses(batch, generator)
            n = self.batch_len(batch)
            totals += np.array([loss.item() for loss in losses]) * n
            count += n
        if count == 0:
            return dict.fromkeys(names, math.nan), 0
        return dict(zip(names, (totals / count).tolist(), strict=True)), count

    def _train_epoch(self, dataset: BatchSource, epoch: int, epochs: int, done: int) -> tuple[np.ndarray, int]:
        from tqdm.auto import tqdm

        self.model.train()
        generator = torch.Generator(device=self.device).manual_seed(self.seed * 1_000_003 + epoch)
        totals, count = np.zeros(1 + len(self.loss_names)), 0
        n_batches = len(dataset)
        bar = tqdm(
            dataset.batches(epoch),
            total=n_batches,
            desc=f"{self.name} {epoch}/{epochs}",
            unit="batch",
            disable=not self.progress,
            dynamic_ncols=True,
            leave=False,
        )
        for batch_index, batch in enumerate(bar, start=1):
            losses = self.losses(batch, generator)
            value = losses[0].item()
            check_finite(value, "training", epoch, batch_index, n_batches, self.files, done, self.hint)
            self.optimizer.zero_grad(set_to_none=True)
            losses[0].backward()
            if self.max_grad_norm is not None:
                nn.utils.clip_grad_norm_(self.model.parameters(), self.max_grad_norm)
            self.optimizer.step()
            n = self.batch_len(batch)
            totals += np.array([value, *(loss.item() for loss in losses[1:])]) * n
            count += n
            if batch_index % 10 == 0:
                bar.set_postfix(loss=f"{totals[0] / count:.{self.precision + 1}f}")
        bar.close()
        return totals, count

    def run(
        self,
        train_set: BatchSource,
        val_set: BatchSource,
        has_val: bool,
        epochs: int,
        progress: Progress,
        provenance: dict[str, Any],
        no_data: Callable[[], str],
        no_val: Callable[[], str] | None = None,
    ) -> Progress:
        """
        Train epochs ``progress.done + 1 .. epochs``.

        :param has_val: whether ``val_set`` holds anything (else the best epoch is by training loss)
        :param provenance: recorded in every checkpoint, with the epoch and history added
        :param no_data: the error message when an epoch had no readable training batch
        :param no_val: the error message when ``has_val`` but the validation pass read nothing (its files skipped)
        :raises NonFiniteLossError: a NaN or infinite loss (the last good checkpoint stays)
        """
        scalars = ScalarLog(self.files.tensorboard if self.tensorboard else None, purge_step=progress.done + 1)
        names = ("loss", *self.loss_names)
        rate_name = self.rate_name or f"{self.unit}_per_s"
        try:
            for epoch in range(progress.done + 1, epochs + 1):
                started = time.perf_counter()
                totals, count = self._train_epoch(train_set, epoch, epochs, progress.done)
                if count == 0:
                    raise UserError(no_data())
                seconds = time.perf_counter() - started
                val, val_count = self._evaluate(val_set)
                if has_val and val_count == 0:
                    raise UserError(
                        no_val()
                        if no_val is not None
                        else "val_fraction: the validation split is empty (its rollout files were skipped); "
                        "add rollouts or use val_fraction 0"
                    )
                check_finite(
                    val["loss"] if has_val else 0.0, "validation", epoch, 0, None, self.files, progress.done, self.hint
                )
                train = totals / count
                row: dict[str, Any] = {"epoch": epoch}
                row.update({f"train_{name}": float(value) for name, value in zip(names, train, strict=True)})
                row.update({f"val_{name}": val[name] for name in names})
                row.update(
                    {f"train_{self.unit}": count, "seconds": round(seconds, 3), rate_name: round(count / seconds, 1)}
                )
                progress.history.append(row)
                score = row["val_loss"] if has_val else row["train_loss"]
                record = {**provenance, "epoch": epoch, "history": progress.history}
                if score < progress.best_loss:
                    progress.best_loss, progress.best_epoch = score, epoch
                    self.save_best({**record, "best_epoch": epoch})
                progress.done = epoch
                self.save_last({**record, "best_epoch": progress.best_epoch}, progress.training_state(self.optimizer))
                write_history_csv(self.files.csv, progress.history)
                scalars.log(row, epoch)
                if self.after_epoch is not None:
                    self.after_epoch(epoch)
                digits = self.precision
                parts = ", ".join(f"{name} {row[f'train_{name}']:.{digits}f}" for name in self.loss_names)
                self.say(
                    f"{self.name} epoch {epoch}/{epochs}: train {row['train_loss']:.{digits}f} ({parts}), "
                    f"val {row['val_loss']:.{digits}f}, {row[rate_name]:.0f} {self.unit}/s"
                    + (" *best*" if progress.best_epoch == epoch else "")
                )
        finally:
            scalars.close()
        return progress
