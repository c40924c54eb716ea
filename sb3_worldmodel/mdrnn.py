"""MDN-RNN of Ha & Schmidhuber (2018): an LSTM over [z_t, a_t] predicting p(z_{t+1}), the reward and done."""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from sb3_worldmodel.checkpoint import file_sha256, load_checkpoint, save_checkpoint
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.vae import (
    ConvVAE,
    ScalarLog,
    TrainingFiles,
    TrainResult,
    check_finite,
    check_train_settings,
    frames_to_tensor,
    load_vae,
    resolve_device,
    restore_training,
    write_history_csv,
)

if TYPE_CHECKING:
    from sb3_worldmodel.data import RolloutRef, SkipLog

LSTMState = tuple[torch.Tensor, torch.Tensor]


class MDRNNOutput(NamedTuple):
    """Predictions for step t+1. Shapes for a (B, T) batch: mus and sigmas (B, T, K, Z), the rest (B, T[, K])."""

    mus: torch.Tensor
    sigmas: torch.Tensor
    log_pi: torch.Tensor
    reward: torch.Tensor
    done_logit: torch.Tensor


class MDRNN(nn.Module):
    """
    LSTM over the concatenation [z_t, a_t] with a linear head giving a mixture of ``n_gaussians`` diagonal
    Gaussians over z_{t+1} (means, standard deviations, mixing log-probabilities) plus a reward and a done logit.

    :param z_size: size of the VAE latent
    :param action_dim: size of the action
    :param hidden_size: LSTM hidden size (h in the 288-d observation [z, h])
    :param n_gaussians: mixture components
    """

    def __init__(self, z_size: int = 32, action_dim: int = 3, hidden_size: int = 256, n_gaussians: int = 5) -> None:
        super().__init__()
        self.z_size = z_size
        self.action_dim = action_dim
        self.hidden_size = hidden_size
        self.n_gaussians = n_gaussians
        self.lstm = nn.LSTM(z_size + action_dim, hidden_size, batch_first=True)
        self.head = nn.Linear(hidden_size, n_gaussians * (2 * z_size + 1) + 2)

    def initial_state(self, batch_size: int, device: torch.device | str | None = None) -> LSTMState:
        """h_0 = c_0 = 0, each (batch_size, hidden_size)."""
        device = device if device is not None else self.head.weight.device
        zeros = torch.zeros(batch_size, self.hidden_size, device=device)
        return zeros, zeros.clone()

    def _split_head(self, hidden: torch.Tensor) -> MDRNNOutput:
        out = self.head(hidden)
        k, z = self.n_gaussians, self.z_size
        mus = out[..., : k * z].unflatten(-1, (k, z))
        sigmas = out[..., k * z : 2 * k * z].unflatten(-1, (k, z)).exp()
        log_pi = F.log_softmax(out[..., 2 * k * z : 2 * k * z + k], dim=-1)
        return MDRNNOutput(mus, sigmas, log_pi, out[..., -2], out[..., -1])

    def forward(
        self, z: torch.Tensor, actions: torch.Tensor, state: LSTMState | None = None
    ) -> tuple[MDRNNOutput, LSTMState]:
        """
        Run over whole sequences.

        :param z: latents (B, T, z_size)
        :param actions: actions (B, T, action_dim)
        :param state: optional (h, c), each (B, hidden_size); zeros when None
        :return: predictions for every step and the final (h, c)
        """
        lstm_state = None if state is None else (state[0].unsqueeze(0), state[1].unsqueeze(0))
        hidden, (h, c) = self.lstm(torch.cat([z, actions], dim=-1), lstm_state)
        return self._split_head(hidden), (h.squeeze(0), c.squeeze(0))

    def step(self, z: torch.Tensor, action: torch.Tensor, state: LSTMState) -> LSTMState:
        """
        One-step cell sharing the LSTM's weights: (z_t, a_t, (h_t, c_t)) -> (h_{t+1}, c_{t+1}).

        :param z: latents (B, z_size)
        :param action: actions (B, action_dim)
        :param state: (h, c), each (B, hidden_size)
        """
        lstm = self.lstm
        return torch.lstm_cell(
            torch.cat([z, action], dim=-1),
            state,
            lstm.weight_ih_l0,
            lstm.weight_hh_l0,
            lstm.bias_ih_l0,
            lstm.bias_hh_l0,
        )

    def predict(self, state: LSTMState) -> MDRNNOutput:
        """Predictions for the next step from a state returned by :meth:`step`."""
        return self._split_head(state[0])


def gmm_nll(z_next: torch.Tensor, mus: torch.Tensor, sigmas: torch.Tensor, log_pi: torch.Tensor) -> torch.Tensor:
    """
    Negative log-likelihood of z_next under the Gaussian mixture (the paper's eq. 7), averaged over all
    leading dimensions. Computed in log space with logsumexp, so it stays finite for far-off targets.

    :param z_next: targets (..., Z)
    :param mus: means (..., K, Z)
    :param sigmas: standard deviations (..., K, Z)
    :param log_pi: mixing log-probabilities (..., K)
    """
    z = z_next.unsqueeze(-2)
    log_prob = -0.5 * ((z - mus) / sigmas).pow(2) - sigmas.log() - 0.5 * math.log(2 * math.pi)
    return -torch.logsumexp(log_pi + log_prob.sum(dim=-1), dim=-1).mean()


class MDRNNLoss(NamedTuple):
    total: torch.Tensor
    gmm: torch.Tensor
    reward: torch.Tensor
    done: torch.Tensor


def mdrnn_loss(
    output: MDRNNOutput,
    z_next: torch.Tensor,
    rewards: torch.Tensor,
    dones: torch.Tensor,
    reward_weight: float = 1.0,
    done_weight: float = 1.0,
) -> MDRNNLoss:
    """
    GMM negative log-likelihood + ``reward_weight`` x reward MSE + ``done_weight`` x done BCE.

    :param output: the MDRNN's predictions for steps 1..T
    :param z_next: the latents of steps 1..T (B, T, Z)
    :param rewards: rewards received on each transition (B, T)
    :param dones: whether each transition ended the episode (B, T), 0/1
    """
    gmm = gmm_nll(z_next, output.mus, output.sigmas, output.log_pi)
    reward = F.mse_loss(output.reward, rewards)
    done = F.binary_cross_entropy_with_logits(output.done_logit, dones.float())
    return MDRNNLoss(gmm + reward_weight * reward + done_weight * done, gmm, reward, done)


# --------------------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------------------
@dataclass
class MDRNNTrainConfig:
    """Settings of :func:`train_mdrnn` (``sb3-wm train-mdrnn``)."""

    data: list[str]
    """Rollout folders written by ``sb3-wm collect``."""
    vae: str
    """VAE checkpoint from ``sb3-wm train-vae``: encodes the frames and becomes part of the world model."""
    out: str
    """World-model checkpoint (the best epoch) that WorldModelObsWrapper loads; ``.last.pt``, ``.csv``, ``.tb/``
    go beside it."""
    epochs: int = 20
    """Total epochs; a resumed run trains the remaining ones."""
    seq_len: int = 32
    """Steps per training sequence (the paper: 32)."""
    batch_size: int = 16
    """Sequences per batch (the paper: 16)."""
    lr: float = 1e-3
    """Adam learning rate."""
    device: str = "auto"
    """Torch device: auto (CUDA when available), cpu, cuda, ..."""
    val_fraction: float = 0.05
    """Fraction of rollouts held out for validation (the same split as train-vae with the same seed); 0: none."""
    max_sequences: int | None = None
    """At most this many training sequences per epoch; None: all."""
    max_val_sequences: int | None = 2_000
    """At most this many validation sequences (the same ones every epoch); None: all."""
    seed: int = 0
    """Seed of the initialisation, the shuffling, the z sampling and the train/validation split."""
    hidden_size: int = 256
    """LSTM hidden size (h in the observation [z, h])."""
    n_gaussians: int = 5
    """Mixture components of the MDN head."""
    reward_weight: float = 1.0
    """Weight of the reward MSE in the loss."""
    done_weight: float = 1.0
    """Weight of the done BCE in the loss."""
    max_grad_norm: float | None = None
    """Clip the gradient norm to this; None: no clipping."""
    chunk_rollouts: int = 64
    """Rollouts' latent series loaded and shuffled together (about 0.26 MB per 1000-step rollout)."""
    encode_batch_size: int = 250
    """Frames per VAE forward pass when encoding the rollouts."""
    progress: bool = True
    """Progress bars and per-epoch lines."""
    tensorboard: bool = True
    """Write TensorBoard scalars."""


def latent_cache_dir(data_dir: str | os.PathLike, vae_sha256: str) -> Path:
    """Where the latent series of a rollout folder encoded by a VAE (named by its file's hash) are cached."""
    return Path(data_dir) / f"latents-{vae_sha256[:16]}"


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
    :return: the series file of each readable rollout, by rollout path
    """
    from tqdm.auto import tqdm

    from sb3_worldmodel.data import CorruptRolloutError, Rollout, RolloutRef, SkipLog, save_series

    skip_log = skip_log if skip_log is not None else SkipLog()
    series: dict[Path, RolloutRef] = {}
    todo = []
    for ref in refs:
        target = latent_cache_dir(ref.path.parent, vae_sha256) / ref.path.name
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


@torch.no_grad()
def _evaluate_mdrnn(model: MDRNN, dataset, device: torch.device, config: MDRNNTrainConfig) -> dict[str, float]:
    model.eval()
    generator = torch.Generator(device=device).manual_seed(config.seed)  # the same z samples every epoch
    totals, count = np.zeros(4), 0
    for batch in dataset.batches(0):
        losses = _batch_losses(model, batch, device, generator, config)
        n = len(batch["actions"])
        totals += np.array([loss.item() for loss in losses]) * n
        count += n
    if count == 0:
        return dict.fromkeys(("loss", "gmm", "reward", "done"), math.nan)
    return dict(zip(("loss", "gmm", "reward", "done"), (totals / count).tolist(), strict=True))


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
    ``config.out`` as a complete :class:`~sb3_worldmodel.world_model.WorldModel` (VAE + MDRNN +
    preprocessing), every epoch to ``<out>.last.pt`` with the optimizer state.

    :param config: the settings
    :return: the checkpoints, the history and the best epoch
    :raises UserError: bad settings, data or VAE file
    :raises NonFiniteLossError: a NaN or infinite loss (the last good checkpoint stays)
    """
    from tqdm.auto import tqdm

    from sb3_worldmodel.data import SequenceDataset, SkipLog, open_rollout_dirs, split_rollouts
    from sb3_worldmodel.world_model import Preprocessing, WorldModel, WorldModelConfig

    check_train_settings(
        epochs=config.epochs,
        seq_len=config.seq_len,
        batch_size=config.batch_size,
        lr=config.lr,
        max_sequences=config.max_sequences,
        max_val_sequences=config.max_val_sequences,
        hidden_size=config.hidden_size,
        n_gaussians=config.n_gaussians,
        max_grad_norm=config.max_grad_norm,
        chunk_rollouts=config.chunk_rollouts,
        encode_batch_size=config.encode_batch_size,
    )
    for name in ("reward_weight", "done_weight"):
        value = getattr(config, name)
        if not (math.isfinite(value) and value >= 0):
            raise UserError(f"--{name.replace('_', '-')}: must be a finite number >= 0, got {value}")
    device = resolve_device(config.device)
    skip_log = SkipLog()
    refs, preprocessing = open_rollout_dirs(config.data, skip_log)
    vae, vae_content = load_vae(config.vae, device)
    preprocessing_dict = dataclasses.asdict(preprocessing)
    if vae_content["preprocessing"] != preprocessing_dict:
        raise UserError(
            f"--vae '{config.vae}': trained on frames preprocessed as {vae_content['preprocessing']}, "
            f"the data folders hold {preprocessing_dict}"
        )
    vae_sha = file_sha256(config.vae)
    train_refs, val_refs = split_rollouts(refs, config.val_fraction, config.seed)
    files = TrainingFiles.beside(config.out)
    say = tqdm.write if config.progress else (lambda *_: None)

    series = encode_rollouts(refs, vae, vae_sha, device, config.encode_batch_size, skip_log, config.progress)
    train_series = [series[ref.path] for ref in train_refs if ref.path in series]
    val_series = [series[ref.path] for ref in val_refs if ref.path in series]
    action_dim = _action_dim(train_series + val_series)

    torch.manual_seed(config.seed)
    model = MDRNN(vae.z_size, action_dim, config.hidden_size, config.n_gaussians).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    history: list[dict[str, Any]] = []
    best_loss, best_epoch, done = math.inf, 0, 0
    if files.last.exists():
        content = load_checkpoint(files.last, "mdrnn", device)
        if content.get("vae_sha256") != vae_sha:
            say(f"train-mdrnn: the VAE changed since {files.last} was written; training from scratch")
        elif content.get("config") != _mdrnn_config(model):
            raise UserError(
                f"--out '{config.out}': its run ({files.last}) has sizes {content.get('config')}, these settings "
                f"give {_mdrnn_config(model)}; choose another --out or delete {files.last}"
            )
        else:
            history, best_loss, best_epoch, done = restore_training(
                content, model, optimizer, config.lr, config.epochs, f"train-mdrnn: {files.last}", say
            )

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
            f"--seq-len {config.seq_len}: no training rollout has that many steps "
            f"(longest: {max((r.length for r in train_series), default=0)}); use a smaller --seq-len"
        )
    has_val = val_set.num_sequences() > 0
    world_model = WorldModel(
        WorldModelConfig(
            vae.z_size, config.hidden_size, action_dim, config.n_gaussians, Preprocessing(**preprocessing_dict)
        )
    )
    world_model.vae.load_state_dict(vae.state_dict())
    provenance_base = {
        "trained": True,
        "data": [str(Path(d).resolve()) for d in ([config.data] if isinstance(config.data, str) else config.data)],
        "vae": {
            "path": str(Path(config.vae).resolve()),
            "sha256": vae_sha,
            "provenance": vae_content.get("provenance", {}),
        },
        "rollouts": {"train": len(train_series), "val": len(val_series)},
        "train_config": dataclasses.asdict(config),
        "device": str(device),
        "torch": str(torch.__version__),
    }
    scalars = ScalarLog(files.tensorboard if config.tensorboard else None, purge_step=done + 1)
    hint = "try a lower --lr or --max-grad-norm"
    try:
        for epoch in range(done + 1, config.epochs + 1):
            model.train()
            generator = torch.Generator(device=device).manual_seed(config.seed * 1_000_003 + epoch)
            totals, count, started = np.zeros(4), 0, time.perf_counter()
            n_batches = len(train_set)
            bar = tqdm(
                train_set.batches(epoch),
                total=n_batches,
                desc=f"mdrnn {epoch}/{config.epochs}",
                unit="batch",
                disable=not config.progress,
                dynamic_ncols=True,
                leave=False,
            )
            for batch_index, batch in enumerate(bar, start=1):
                losses = _batch_losses(model, batch, device, generator, config)
                value = losses.total.item()
                check_finite(value, "training", epoch, batch_index, n_batches, files, done, hint)
                optimizer.zero_grad(set_to_none=True)
                losses.total.backward()
                if config.max_grad_norm is not None:
                    nn.utils.clip_grad_norm_(model.parameters(), config.max_grad_norm)
                optimizer.step()
                n = len(batch["actions"])
                totals += np.array([value, losses.gmm.item(), losses.reward.item(), losses.done.item()]) * n
                count += n
                if batch_index % 10 == 0:
                    bar.set_postfix(loss=f"{totals[0] / count:.3f}")
            bar.close()
            if count == 0:
                raise UserError(f"--data: no readable training sequences ({skip_log.summary() or 'too short'})")
            seconds = time.perf_counter() - started
            val = _evaluate_mdrnn(model, val_set, device, config)
            check_finite(val["loss"] if has_val else 0.0, "validation", epoch, 0, None, files, done, hint)
            train = totals / count
            row = {
                "epoch": epoch,
                "train_loss": float(train[0]),
                "train_gmm": float(train[1]),
                "train_reward": float(train[2]),
                "train_done": float(train[3]),
                "val_loss": val["loss"],
                "val_gmm": val["gmm"],
                "val_reward": val["reward"],
                "val_done": val["done"],
                "train_sequences": count,
                "seconds": round(seconds, 3),
                "sequences_per_s": round(count / seconds, 1),
            }
            history.append(row)
            score = row["val_loss"] if has_val else row["train_loss"]
            provenance = {**provenance_base, "epoch": epoch, "history": history}
            if score < best_loss:
                best_loss, best_epoch = score, epoch
                world_model.mdrnn.load_state_dict(model.state_dict())
                world_model.save(files.best, provenance={**provenance, "best_epoch": epoch})
            save_checkpoint(
                files.last,
                "mdrnn",
                {
                    "config": _mdrnn_config(model),
                    "state_dict": model.state_dict(),
                    "vae_sha256": vae_sha,
                    "preprocessing": preprocessing_dict,
                    "provenance": {**provenance, "best_epoch": best_epoch},
                    "training": {
                        "optimizer": optimizer.state_dict(),
                        "epoch": epoch,
                        "history": history,
                        "best_loss": best_loss,
                        "best_epoch": best_epoch,
                    },
                },
            )
            done = epoch
            write_history_csv(files.csv, history)
            scalars.log(row, epoch)
            say(
                f"mdrnn epoch {epoch}/{config.epochs}: train {row['train_loss']:.3f} (gmm {row['train_gmm']:.3f}, "
                f"reward {row['train_reward']:.3f}, done {row['train_done']:.3f}), val {row['val_loss']:.3f}, "
                f"{row['sequences_per_s']:.0f} sequences/s" + (" *best*" if best_epoch == epoch else "")
            )
    finally:
        scalars.close()
    if skip_log.summary():
        say(f"train-mdrnn: {skip_log.summary()}")
    return TrainResult(str(files.best), str(files.last), done, best_epoch, best_loss, history, len(skip_log))


def _action_dim(series: list[RolloutRef]) -> int:
    from sb3_worldmodel.data import CorruptRolloutError, load_series

    for ref in series:
        try:
            return int(load_series(ref.path)["actions"].shape[1])
        except CorruptRolloutError:
            continue
    return 3


__all__ = [
    "MDRNN",
    "LSTMState",
    "MDRNNLoss",
    "MDRNNOutput",
    "MDRNNTrainConfig",
    "encode_rollouts",
    "gmm_nll",
    "latent_cache_dir",
    "mdrnn_loss",
    "train_mdrnn",
]
