"""
Rollout collection, the on-disk rollout format and streaming datasets over it.

A rollout folder (what ``sb3-wm collect`` writes) holds::

    meta.json           format, preprocessing and collection settings (checked when a run resumes)
    manifest.jsonl      one JSON line per rollout: file, seed, length, return, policy
    rollout_0000042.npz one compressed file per rollout, named by its seed:
                        frames uint8 (T+1, 64, 64, 3), the frame after reset first; actions float32 (T, 3);
                        rewards float32 (T,); terminated, truncated bool (T,); seed int64 ()

Rollout i of ``collect --seed S`` uses seed S + i for the track, and for the Brownian noise, so a data
set is the same whatever the number of workers. Files appear under their final name only once complete.

The datasets never hold more than a chunk of rollouts in memory: :class:`FrameDataset` (VAE) loads
``chunk_rollouts`` random rollouts at a time and yields shuffled batches of their frames;
:class:`SequenceDataset` (MDRNN) does the same with length-L sequences of latent series, cut inside
one rollout each.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import queue
import tempfile
import threading
import time
import traceback
import warnings
import zipfile
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from sb3_worldmodel.checkpoint import atomic_write
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.world_model import Preprocessing

if TYPE_CHECKING:
    from sb3_worldmodel.evaluate import BackendConfig

DATA_FORMAT = "sb3-worldmodel-rollouts"
DATA_FORMAT_VERSION = 1
META_FILE = "meta.json"
MANIFEST_FILE = "manifest.jsonl"
ROLLOUT_GLOB = "rollout_*.npz"
BROWNIAN_SIGMA = math.sqrt(1 / 50)
"""Step standard deviation of the paper's Brownian random agent (variance 1/50, as in ctallec/world-models)."""


def rollout_name(seed: int) -> str:
    """File name of the rollout with this seed."""
    return f"rollout_{seed:07d}.npz"


class CorruptRolloutError(ValueError):
    """A rollout file that cannot be read (truncated, corrupt or not a rollout)."""


class CorruptRolloutWarning(UserWarning):
    """A rollout file was skipped because it cannot be read."""


class RolloutWorkerError(RuntimeError):
    """
    A collection worker failed. ``str(exc)`` names the rollout and the cause; ``worker_traceback`` is
    the traceback text from the worker process.
    """

    def __init__(self, message: str, worker_traceback: str = "") -> None:
        super().__init__(message, worker_traceback)
        self.message = message
        self.worker_traceback = worker_traceback

    def __str__(self) -> str:
        return self.message


# --------------------------------------------------------------------------------------------------------------
# Storage format
# --------------------------------------------------------------------------------------------------------------
@dataclass
class Rollout:
    """One episode as stored on disk."""

    frames: np.ndarray
    """uint8 (T+1, H, W, 3): preprocessed frames, the one after reset first."""
    actions: np.ndarray
    """float32 (T, action_dim): the action taken after frames[t]."""
    rewards: np.ndarray
    """float32 (T,): reward of each step."""
    terminated: np.ndarray
    """bool (T,): the step ended the episode (lap complete or off the playfield)."""
    truncated: np.ndarray
    """bool (T,): the step hit the time limit."""
    seed: int
    """Seed of ``env.reset`` (and of the Brownian noise)."""

    @property
    def length(self) -> int:
        """Number of steps T."""
        return len(self.actions)

    def save(self, path: str | os.PathLike) -> None:
        """Write as a compressed ``.npz``, atomically (a temporary name renamed when complete)."""

        def write(tmp: str) -> None:
            with open(tmp, "wb") as file:
                self._write_npz(file)

        atomic_write(path, write)

    def to_bytes(self) -> bytes:
        """The compressed ``.npz`` file :meth:`save` writes, in memory (Ray workers send rollouts to the driver)."""
        import io

        buffer = io.BytesIO()
        self._write_npz(buffer)
        return buffer.getvalue()

    def _write_npz(self, file) -> None:
        np.savez_compressed(
            file,
            frames=self.frames,
            actions=self.actions,
            rewards=self.rewards,
            terminated=self.terminated,
            truncated=self.truncated,
            seed=np.int64(self.seed),
        )

    @classmethod
    def load(cls, path: str | os.PathLike) -> Rollout:
        """
        Read a rollout file and check its arrays.

        :raises CorruptRolloutError: the file is truncated, corrupt or not a rollout
        """
        arrays = _load_npz(path, ("frames", "actions", "rewards", "terminated", "truncated", "seed"))
        rollout = cls(
            frames=arrays["frames"],
            actions=arrays["actions"],
            rewards=arrays["rewards"],
            terminated=arrays["terminated"],
            truncated=arrays["truncated"],
            seed=int(arrays["seed"]),
        )
        t = rollout.length
        if not (
            rollout.frames.dtype == np.uint8
            and rollout.frames.ndim == 4
            and len(rollout.frames) == t + 1
            and rollout.actions.ndim == 2
            and rollout.rewards.shape == rollout.terminated.shape == rollout.truncated.shape == (t,)
        ):
            raise CorruptRolloutError(f"{path}: arrays of unexpected shapes or types")
        return rollout


def _load_npz(path: str | os.PathLike, keys: Sequence[str]) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {key: npz[key] for key in keys}
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, zlib.error) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CorruptRolloutError(f"{path}: unreadable ({reason})") from exc


def read_meta(data_dir: str | os.PathLike) -> dict[str, Any]:
    """
    The ``meta.json`` of a rollout folder.

    :raises UserError: the folder is missing or is not a rollout folder
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise UserError(f"data folder '{data_dir}': no such folder")
    path = data_dir / META_FILE
    if not path.is_file():
        raise UserError(
            f"data folder '{data_dir}': not a rollout folder (no {META_FILE}); write one with sb3-wm collect"
        )
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"data folder '{data_dir}': unreadable {META_FILE} ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != DATA_FORMAT:
        raise UserError(f"data folder '{data_dir}': {META_FILE} is not an {DATA_FORMAT} file")
    if not isinstance(meta.get("format_version"), int) or meta["format_version"] > DATA_FORMAT_VERSION:
        raise UserError(
            f"data folder '{data_dir}': format version {meta.get('format_version')} is newer than this "
            f"sb3-worldmodel reads ({DATA_FORMAT_VERSION}); upgrade sb3-worldmodel"
        )
    return meta


def read_manifest(data_dir: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """Manifest entries by file name. Lines cut short by a killed run are ignored."""
    path = Path(data_dir) / MANIFEST_FILE
    entries: dict[str, dict[str, Any]] = {}
    if not path.is_file():
        return entries
    for line in path.read_text().splitlines():
        try:
            entry = json.loads(line)
        except ValueError:
            continue
        if isinstance(entry, dict) and isinstance(entry.get("file"), str):
            entries[entry["file"]] = entry
    return entries


def _manifest_entry(rollout: Rollout, policy: str) -> dict[str, Any]:
    return {
        "file": rollout_name(rollout.seed),
        "seed": rollout.seed,
        "length": rollout.length,
        "return": round(float(rollout.rewards.sum(dtype=np.float64)), 4),
        "terminated": bool(rollout.terminated.any()),
        "policy": policy,
    }


def _write_manifest(data_dir: Path, entries: dict[str, dict[str, Any]]) -> None:
    lines = "".join(json.dumps(entries[name]) + "\n" for name in sorted(entries))
    atomic_write(data_dir / MANIFEST_FILE, lambda tmp: Path(tmp).write_text(lines))


# --------------------------------------------------------------------------------------------------------------
# Collection
# --------------------------------------------------------------------------------------------------------------
class FrameRecorder(gym.Wrapper):
    """
    Record what the raw env does, preprocessed, while the policy acts (possibly through its own wrappers on top).

    Put it directly on the raw env, under any observation wrappers of an agent: it stores the raw frames
    (resized with ``preprocessing``), the actions the env received, rewards and end flags, and passes
    everything through unchanged.

    :param env: a CarRacing-v3 env
    :param preprocessing: frame preprocessing applied before storing
    """

    def __init__(self, env: gym.Env, preprocessing: Preprocessing) -> None:
        super().__init__(env)
        self.preprocessing = preprocessing
        self._seed = 0
        self._clear()

    def _clear(self) -> None:
        self._frames: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []
        self._rewards: list[float] = []
        self._terminated: list[bool] = []
        self._truncated: list[bool] = []

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        frame, info = self.env.reset(seed=seed, options=options)
        self._clear()
        self._seed = -1 if seed is None else seed
        self._frames.append(self.preprocessing(frame))
        return frame, info

    def step(self, action):
        frame, reward, terminated, truncated, info = self.env.step(action)
        self._frames.append(self.preprocessing(frame))
        self._actions.append(np.asarray(action, dtype=np.float32))
        self._rewards.append(float(reward))
        self._terminated.append(bool(terminated))
        self._truncated.append(bool(truncated))
        return frame, reward, terminated, truncated, info

    def rollout(self) -> Rollout:
        """The episode recorded since the last reset."""
        action_dim = self.env.action_space.shape[0]
        return Rollout(
            frames=np.stack(self._frames),
            actions=np.stack(self._actions) if self._actions else np.zeros((0, action_dim), np.float32),
            rewards=np.asarray(self._rewards, dtype=np.float32),
            terminated=np.asarray(self._terminated, dtype=bool),
            truncated=np.asarray(self._truncated, dtype=bool),
            seed=self._seed,
        )


class BrownianPolicy:
    """
    The paper's random agent: the action does a random walk inside the action box,
    a_0 ~ U(box), a_{t+1} = clip(a_t + N(0, sigma^2)).

    :param action_space: a Box action space
    :param sigma: standard deviation of each step
    :param seed: seed of the walk
    """

    def __init__(self, action_space: gym.spaces.Box, sigma: float = BROWNIAN_SIGMA, seed: int = 0) -> None:
        self.low = action_space.low.astype(np.float64)
        self.high = action_space.high.astype(np.float64)
        self.sigma = sigma
        self.rng = np.random.default_rng(seed)
        self.action = self.rng.uniform(self.low, self.high)

    def __call__(self) -> np.ndarray:
        """The next action (the first call returns a_0)."""
        action = self.action
        self.action = np.clip(action + self.rng.normal(0.0, self.sigma, action.shape), self.low, self.high)
        return action.astype(np.float32)


@dataclass
class CollectConfig:
    """Settings of :func:`collect_rollouts` (``sb3-wm collect``)."""

    out: str
    """Rollout folder to write (created; a folder already holding rollouts is resumed)."""
    rollouts: int
    """Number of rollouts; rollout i uses seed ``seed + i``."""
    workers: int | None = None
    """Worker processes; None: the CPU count. 1 collects in this process."""
    policy: str = "brownian"
    """``"brownian"`` (random walk in the action box) or the folder of an agent from ``sb3-wm train``."""
    noise: float | None = None
    """Brownian step std (None: sqrt(1/50)); for an agent, std of Gaussian noise added to its actions (None: 0)."""
    max_steps: int | None = None
    """Stop each rollout after this many steps (None: CarRacing's 1000)."""
    seed: int = 0
    """Seed of the first rollout."""
    stock_env: bool = False
    """Use stock CarRacing-v3 instead of the fast, pixel-identical version."""
    preprocessing: Preprocessing = field(default_factory=Preprocessing)
    """Frame preprocessing (the world model's); stored in meta.json and from there in the checkpoints."""
    progress: bool = True
    """Show a progress bar."""
    backend: BackendConfig | None = None
    """Where rollouts are collected (None: local worker processes; Ray: ``workers`` None is one actor per CPU)."""


@dataclass
class CollectSummary:
    """What :func:`collect_rollouts` did."""

    out: str
    """The rollout folder."""
    collected: int
    """Rollouts written by this run."""
    skipped: int
    """Rollouts already on disk (not collected again)."""
    frames: int
    """Env steps of the rollouts written by this run."""
    seconds: float
    """Wall time of the collection."""
    bytes: int
    """Bytes on disk of the rollouts written by this run."""
    mean_return: float
    """Mean return of the rollouts written by this run (nan if none)."""
    workers: int
    """Worker processes used."""

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("nan")

    @property
    def bytes_per_frame(self) -> float:
        return self.bytes / self.frames if self.frames else float("nan")

    def __str__(self) -> str:
        if not self.collected:
            return f"{self.out}: nothing to collect, all {self.skipped} rollouts are already on disk"
        text = (
            f"{self.out}: collected {self.collected} rollouts ({self.frames} steps) in {self.seconds:.1f} s "
            f"with {self.workers} worker(s), {self.frames_per_s:.0f} frames/s"
        )
        if self.collected:
            text += (
                f", {self.bytes / 1e6:.1f} MB ({self.bytes_per_frame:.0f} B/frame), mean return {self.mean_return:.1f}"
            )
        return text + f"; {self.skipped} already on disk"


@dataclass(frozen=True)
class _CollectorSpec:
    out: str
    policy: str
    noise: float
    max_steps: int | None
    fast: bool
    preprocessing: dict[str, Any]


class _Collector:
    """Env (+ agent) of one worker; collects and writes rollouts by seed."""

    def __init__(self, spec: _CollectorSpec) -> None:
        from sb3_worldmodel.envs import make_car_racing

        self.spec = spec
        kwargs = {} if spec.max_steps is None else {"max_episode_steps": spec.max_steps}
        raw_env = make_car_racing(fast=spec.fast, **kwargs)
        self.recorder = FrameRecorder(raw_env, Preprocessing(**spec.preprocessing))
        self.agent = None
        self.env: gym.Env = self.recorder
        if spec.policy != "brownian":
            self.agent = _load_agent(spec.policy)
            self.env = self.agent.wrap_env(self.recorder)

    def rollout(self, seed: int) -> Rollout:
        """Collect the rollout of ``seed`` (in memory)."""
        return self._brownian(seed) if self.agent is None else self._agent(seed)

    def collect(self, seed: int) -> dict[str, Any]:
        rollout = self.rollout(seed)
        path = Path(self.spec.out) / rollout_name(seed)
        rollout.save(path)
        entry = _manifest_entry(rollout, self.spec.policy)
        entry["bytes"] = path.stat().st_size
        return entry

    def _brownian(self, seed: int) -> Rollout:
        policy = BrownianPolicy(self.recorder.action_space, self.spec.noise, seed)
        self.recorder.reset(seed=seed)
        done = False
        while not done:
            _, _, terminated, truncated, _ = self.recorder.step(policy())
            done = terminated or truncated
        return self.recorder.rollout()

    def _agent(self, seed: int) -> Rollout:
        rng = np.random.default_rng(seed)
        space = self.env.action_space
        obs, _ = self.env.reset(seed=seed)
        done = False
        while not done:
            action, _ = self.agent.predict(obs, deterministic=True)
            if self.spec.noise > 0:
                action = np.clip(action + rng.normal(0.0, self.spec.noise, np.shape(action)), space.low, space.high)
            obs, _, terminated, truncated, _ = self.env.step(action)
            done = terminated or truncated
        return self.recorder.rollout()

    def close(self) -> None:
        self.env.close()


def _load_agent(agent_dir: str):
    try:
        from sb3_worldmodel.agents import load_agent
    except ImportError as exc:
        raise UserError(f"--policy '{agent_dir}': agent policies need sb3_worldmodel.agents ({exc})") from exc
    return load_agent(agent_dir)


_WORKER: _Collector | None = None
_WORKER_INIT_ERROR = ""


def _worker_init(spec: _CollectorSpec) -> None:
    global _WORKER, _WORKER_INIT_ERROR
    import cv2
    import torch

    torch.set_num_threads(1)  # one process per core already: no thread pools fighting over the cores
    cv2.setNumThreads(1)
    # A raising initializer only gives the main process a BrokenProcessPool without the cause: keep the error
    # and raise it from the first task, which names the rollout.
    try:
        _WORKER = _Collector(spec)
    except Exception as exc:
        _WORKER = None
        _WORKER_INIT_ERROR = f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"


def _worker_collect(index_seed: tuple[int, int]) -> dict[str, Any]:
    index, seed = index_seed
    try:
        if _WORKER is None:
            raise RuntimeError(f"the worker could not create its env or agent: {_WORKER_INIT_ERROR}")
        return _WORKER.collect(seed)
    except UserError as exc:
        raise UserError(f"rollout {index} (seed {seed}): {exc}") from None
    except Exception as exc:
        raise RolloutWorkerError(
            f"rollout {index} (seed {seed}) failed in a worker: {type(exc).__name__}: {exc}", traceback.format_exc()
        ) from None


def _collect_in_process(spec: _CollectorSpec, todo: list[tuple[int, int]]) -> Iterator[dict[str, Any]]:
    collector = _Collector(spec)
    try:
        for index, seed in todo:
            try:
                yield collector.collect(seed)
            except UserError as exc:
                raise UserError(f"rollout {index} (seed {seed}): {exc}") from None
            except Exception as exc:
                raise RolloutWorkerError(
                    f"rollout {index} (seed {seed}) failed: {type(exc).__name__}: {exc}", traceback.format_exc()
                ) from exc
    finally:
        collector.close()


def _collect_in_pool(spec: _CollectorSpec, todo: list[tuple[int, int]], workers: int) -> Iterator[dict[str, Any]]:
    # spawn, not fork: the parent may already run torch/OpenMP threads, which a forked child can deadlock on.
    # ProcessPoolExecutor rather than multiprocessing.Pool: a worker that dies (OOM-killed, segfault) raises
    # BrokenProcessPool here instead of hanging the pool.
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    context = multiprocessing.get_context("spawn")
    executor = ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init, initargs=(spec,))
    pending_tasks = iter(todo)
    running: dict[Any, tuple[int, int]] = {}
    try:
        # Keep 2 tasks per worker in flight, so an error stops the run without many rollouts queued.
        for task in itertools.islice(pending_tasks, 2 * workers):
            running[executor.submit(_worker_collect, task)] = task
        while running:
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                index, seed = running.pop(future)
                try:
                    result = future.result()
                except BrokenProcessPool as exc:
                    raise RolloutWorkerError(
                        f"rollout {index} (seed {seed}): a worker process died ({exc})", traceback.format_exc()
                    ) from None
                yield result
                for task in itertools.islice(pending_tasks, 1):
                    running[executor.submit(_worker_collect, task)] = task
    finally:
        executor.shutdown(wait=True, cancel_futures=True)


@contextlib.contextmanager
def _folder_lock(folder: Path) -> Iterator[None]:
    try:
        import fcntl
    except ImportError:  # not on POSIX: no lock
        yield
        return
    with open(folder / ".collect.lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            raise UserError(f"--out '{folder}': another sb3-wm collect is writing into this folder") from exc
        yield


def _collection_meta(config: CollectConfig, policy: str, noise: float) -> dict[str, Any]:
    from sb3_worldmodel import __version__

    return {
        "format": DATA_FORMAT,
        "format_version": DATA_FORMAT_VERSION,
        "preprocessing": dataclasses.asdict(config.preprocessing),
        "policy": policy,
        "noise": noise,
        "max_steps": config.max_steps,
        "env": {"id": "CarRacing-v3", "fast": not config.stock_env},
        "package_version": __version__,
    }


def _check_resumable(folder: Path, meta: dict[str, Any]) -> None:
    old = read_meta(folder)
    for key, flag in (("policy", "--policy"), ("noise", "--noise"), ("max_steps", "--max-steps")):
        if old.get(key) != meta[key]:
            raise UserError(
                f"--out '{folder}': was collected with {flag} {old.get(key)}, this run asks for {meta[key]}; "
                "use the same settings to add rollouts, or another --out"
            )
    if old.get("preprocessing") != meta["preprocessing"]:
        raise UserError(
            f"--out '{folder}': was collected with preprocessing {old.get('preprocessing')}, "
            f"this run uses {meta['preprocessing']}; use another --out"
        )


def _is_complete(path: Path) -> bool:
    return path.is_file() and zipfile.is_zipfile(path)


def _validate_collect(config: CollectConfig) -> tuple[str, float, int]:
    if config.rollouts <= 0:
        raise UserError(f"--rollouts: must be a positive integer, got {config.rollouts}")
    if config.workers is not None and config.workers <= 0:
        raise UserError(f"--workers: must be a positive integer, got {config.workers}")
    if config.max_steps is not None and config.max_steps <= 0:
        raise UserError(f"--max-steps: must be a positive integer, got {config.max_steps}")
    if config.seed < 0:
        raise UserError(f"--seed: must be >= 0, got {config.seed}")
    if config.noise is not None and not (math.isfinite(config.noise) and config.noise >= 0):
        raise UserError(f"--noise: must be a finite number >= 0, got {config.noise}")
    if config.policy == "brownian":
        policy, noise = "brownian", BROWNIAN_SIGMA if config.noise is None else config.noise
    else:
        agent_dir = Path(config.policy)
        if not agent_dir.is_dir():
            raise UserError(f"--policy '{config.policy}': neither 'brownian' nor an agent folder")
        policy, noise = str(agent_dir.resolve()), 0.0 if config.noise is None else config.noise
        _load_agent(policy)  # fail here, with a clear message, rather than in every worker
    workers = config.workers or (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count())
    return policy, noise, max(1, workers or 1)


def collect_rollouts(config: CollectConfig) -> CollectSummary:
    """
    Collect rollouts into ``config.out``; rollouts already there are skipped, so running it again resumes.

    :param config: what to collect
    :return: counts, speed and size of what this run wrote
    :raises UserError: a bad setting, or a folder collected with other settings
    :raises RolloutWorkerError: a rollout failed (message: its index, its seed and the cause)
    """
    from tqdm.auto import tqdm

    policy, noise, workers = _validate_collect(config)
    on_ray = config.backend is not None and config.backend.name == "ray"
    if on_ray:
        import sb3_worldmodel.ray_backend  # noqa: F401  (fails now, with the install hint, if Ray is missing)
    folder = Path(config.out)
    if folder.exists() and not folder.is_dir():
        raise UserError(f"--out '{folder}': exists and is not a folder")
    folder.mkdir(parents=True, exist_ok=True)
    meta = _collection_meta(config, policy, noise)
    with _folder_lock(folder):
        if (folder / META_FILE).exists():
            _check_resumable(folder, meta)
        else:
            atomic_write(folder / META_FILE, lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2) + "\n"))
        for stale in folder.glob(".*.tmp"):  # atomic_write's temporaries left by a killed run; safe under the lock
            stale.unlink(missing_ok=True)

        entries = read_manifest(folder)
        todo: list[tuple[int, int]] = []
        for index in range(config.rollouts):
            seed = config.seed + index
            path = folder / rollout_name(seed)
            if not _is_complete(path):
                if path.exists():
                    warnings.warn(f"{path}: not a complete rollout file; collecting it again", CorruptRolloutWarning, 2)
                todo.append((index, seed))
            elif path.name not in entries:  # written by a run killed before its manifest line
                try:
                    entries[path.name] = _manifest_entry(Rollout.load(path), policy)
                except CorruptRolloutError as exc:
                    warnings.warn(f"{exc}; collecting it again", CorruptRolloutWarning, 2)
                    todo.append((index, seed))

        spec = _CollectorSpec(str(folder), policy, noise, config.max_steps, not config.stock_env, meta["preprocessing"])
        workers = min(workers, max(1, len(todo)))
        frames = size = 0
        returns: list[float] = []
        start = time.perf_counter()
        if todo:
            if on_ray:
                from sb3_worldmodel.ray_backend import RayRolloutCollector

                results = RayRolloutCollector(spec, todo, config.workers, config.backend)
                workers = results.workers
            elif workers == 1:
                results = _collect_in_process(spec, todo)
            else:
                results = _collect_in_pool(spec, todo, workers)
            bar = tqdm(total=len(todo), unit="rollout", desc="collect", disable=not config.progress, dynamic_ncols=True)
            try:
                with open(folder / MANIFEST_FILE, "a") as manifest:
                    for entry in results:
                        size += entry.pop("bytes")
                        frames += entry["length"]
                        returns.append(entry["return"])
                        entries[entry["file"]] = entry
                        manifest.write(json.dumps(entry) + "\n")
                        manifest.flush()
                        bar.update()
                        bar.set_postfix(frames_s=f"{frames / (time.perf_counter() - start):.0f}")
            finally:
                bar.close()
                if hasattr(results, "close"):
                    results.close()
                _write_manifest(folder, entries)
        seconds = time.perf_counter() - start
    return CollectSummary(
        out=str(folder),
        collected=len(returns),
        skipped=config.rollouts - len(todo),
        frames=frames,
        seconds=seconds,
        bytes=size,
        mean_return=float(np.mean(returns)) if returns else float("nan"),
        workers=workers,
    )


# --------------------------------------------------------------------------------------------------------------
# Reading rollout folders
# --------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RolloutRef:
    """A rollout file and its length (number of steps), without its arrays."""

    path: Path
    """The ``.npz`` file."""
    length: int
    """Number of steps T (the file has T+1 frames)."""

    @property
    def key(self) -> str:
        """``folder/file``: names the rollout in the train/validation split."""
        return f"{self.path.parent.name}/{self.path.name}"


class SkipLog:
    """Warn once per unreadable rollout file (naming it) and count them for the end-of-run report."""

    def __init__(self) -> None:
        self.skipped: dict[str, str] = {}

    def skip(self, path: str | os.PathLike, reason: str) -> None:
        if str(path) not in self.skipped:
            self.skipped[str(path)] = reason
            warnings.warn(f"skipping rollout file {reason}", CorruptRolloutWarning, stacklevel=3)

    def __contains__(self, path: object) -> bool:
        return str(path) in self.skipped

    def __len__(self) -> int:
        return len(self.skipped)

    def summary(self) -> str:
        """One line: how many files were skipped (empty when none)."""
        if not self.skipped:
            return ""
        names = ", ".join(Path(p).name for p in list(self.skipped)[:5]) + (", ..." if len(self.skipped) > 5 else "")
        return f"skipped {len(self.skipped)} unreadable rollout file(s): {names}"


def open_rollout_dirs(
    data_dirs: str | os.PathLike | Sequence[str | os.PathLike], skip_log: SkipLog | None = None
) -> tuple[list[RolloutRef], Preprocessing]:
    """
    List the rollouts of one or more rollout folders, with their lengths from the manifests.

    :param data_dirs: folders written by :func:`collect_rollouts`
    :param skip_log: where unreadable files are reported (they are left out)
    :return: the rollouts, sorted by folder and seed, and the folders' common preprocessing
    :raises UserError: a missing, foreign or empty folder, or folders with different preprocessing
    """
    if isinstance(data_dirs, (str, os.PathLike)):
        data_dirs = [data_dirs]
    if not data_dirs:
        raise UserError("--data: no rollout folder given")
    skip_log = skip_log if skip_log is not None else SkipLog()
    refs: list[RolloutRef] = []
    preprocessing: dict[str, Any] | None = None
    for data_dir in data_dirs:
        data_dir = Path(data_dir)
        meta = read_meta(data_dir)
        if preprocessing is None:
            preprocessing = meta["preprocessing"]
        elif meta["preprocessing"] != preprocessing:
            raise UserError(
                f"data folder '{data_dir}': preprocessing {meta['preprocessing']} differs from the other "
                f"folders' {preprocessing}"
            )
        manifest = read_manifest(data_dir)
        paths = sorted(data_dir.glob(ROLLOUT_GLOB))
        found = 0
        for path in paths:
            entry = manifest.get(path.name)
            length = entry.get("length") if entry else None
            if not isinstance(length, int):
                try:
                    length = len(_load_npz(path, ("actions",))["actions"])
                except CorruptRolloutError as exc:
                    skip_log.skip(path, str(exc))
                    continue
            refs.append(RolloutRef(path, length))
            found += 1
        if not found:
            raise UserError(f"data folder '{data_dir}': holds no readable rollouts; collect some with sb3-wm collect")
    return refs, Preprocessing(**preprocessing)


def split_rollouts(
    refs: Sequence[RolloutRef], val_fraction: float, seed: int = 0
) -> tuple[list[RolloutRef], list[RolloutRef]]:
    """
    Hold out whole rollouts for validation.

    A rollout's side depends only on its name and ``seed``, so the split is the same for train-vae and
    train-mdrnn, and adding rollouts to a folder does not move the ones already there.

    :return: training and validation rollouts (at least one validation rollout when ``val_fraction > 0``)
    :raises UserError: too few rollouts for the split
    """
    if not 0 <= val_fraction < 1:
        raise UserError(f"--val-fraction: must be in [0, 1), got {val_fraction}")
    if val_fraction == 0:
        return list(refs), []
    if len(refs) < 2:
        raise UserError(f"--val-fraction {val_fraction}: needs at least 2 rollouts, found {len(refs)}")

    def score(ref: RolloutRef) -> float:
        digest = hashlib.sha256(f"{seed}:{ref.key}".encode()).digest()
        return int.from_bytes(digest[:8], "big") / 2**64

    scores = [score(ref) for ref in refs]
    val = [ref for ref, s in zip(refs, scores, strict=True) if s < val_fraction]
    if not val:
        val = [refs[int(np.argmin(scores))]]
    if len(val) == len(refs):
        val = val[:-1]
    val_set = {ref.path for ref in val}
    return [ref for ref in refs if ref.path not in val_set], val


# --------------------------------------------------------------------------------------------------------------
# Streaming datasets
# --------------------------------------------------------------------------------------------------------------
def _prefetch(iterable: Iterable, depth: int = 1) -> Iterator:
    """Run ``iterable`` in a background thread, ``depth`` items ahead (file reads and zlib release the GIL)."""
    items: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def produce() -> None:
        try:
            for item in iterable:
                while not stop.is_set():
                    try:
                        items.put((item, None), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            items.put((done, None))
        except BaseException as exc:  # re-raised in the consumer
            items.put((done, exc))

    thread = threading.Thread(target=produce, daemon=True)
    thread.start()
    try:
        while True:
            item, exc = items.get()
            if item is done:
                if exc is not None:
                    raise exc
                return
            yield item
    finally:
        stop.set()
        with contextlib.suppress(queue.Empty):
            items.get_nowait()
        thread.join(timeout=5)


def _chunked_loads(
    refs: Sequence[RolloutRef],
    order: Sequence[int],
    chunk: int,
    load: Callable[[Path], Any],
    skip_log: SkipLog,
    threads: int = 1,
) -> Iterator[list[tuple[int, Any]]]:
    """
    Load the rollouts ``order`` names, ``chunk`` at a time, leaving out (and reporting) unreadable files.
    With ``threads > 1`` the files of a chunk are read in parallel (zlib releases the GIL while inflating).
    """
    from concurrent.futures import ThreadPoolExecutor

    def attempt(index: int) -> tuple[int, Any, CorruptRolloutError | None]:
        try:
            return index, load(refs[index].path), None
        except CorruptRolloutError as exc:
            return index, None, exc

    executor = ThreadPoolExecutor(threads, thread_name_prefix="sb3wm-load") if threads > 1 else None
    try:
        for begin in range(0, len(order), chunk):
            indices = [index for index in order[begin : begin + chunk] if refs[index].path not in skip_log]
            loaded = []
            for index, value, exc in executor.map(attempt, indices) if executor else map(attempt, indices):
                if exc is None:
                    loaded.append((index, value))
                else:
                    skip_log.skip(refs[index].path, str(exc))
            if loaded:
                yield loaded
    finally:
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)


class FrameDataset:
    """
    Batches of frames (uint8 (B, H, W, 3)) from rollout files, for the VAE, with flat memory.

    Each epoch visits the rollouts in a random order, ``chunk_rollouts`` at a time: a chunk's frames are
    shuffled together and cut into batches (frames left over join the next chunk). The next chunk is
    loaded in a background thread while the current one is consumed, so at most about 2 chunks
    (12 MB per 1000-step rollout each) are in memory whatever the number of rollouts.

    :param refs: the rollouts (see :func:`open_rollout_dirs`)
    :param batch_size: frames per batch
    :param shuffle: shuffle rollouts and frames (training); False visits everything in order (validation)
    :param chunk_rollouts: rollouts loaded and shuffled together
    :param max_frames: at most this many frames per epoch (from random rollouts when shuffling); None: all
    :param seed: seed of the shuffling (epoch ``e`` uses ``[seed, e]``)
    :param skip_log: where unreadable files are reported
    :param prefetch: load the next chunk in a background thread
    :param load_threads: threads reading the files of a chunk in parallel
    """

    def __init__(
        self,
        refs: Sequence[RolloutRef],
        batch_size: int,
        *,
        shuffle: bool = True,
        chunk_rollouts: int = 16,
        max_frames: int | None = None,
        seed: int = 0,
        skip_log: SkipLog | None = None,
        prefetch: bool = True,
        load_threads: int = min(4, os.cpu_count() or 1),
    ) -> None:
        if batch_size <= 0 or chunk_rollouts <= 0:
            raise ValueError("batch_size and chunk_rollouts must be positive")
        self.refs = list(refs)
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.chunk_rollouts = chunk_rollouts
        self.max_frames = max_frames
        self.seed = seed
        self.skip_log = skip_log if skip_log is not None else SkipLog()
        self.prefetch = prefetch
        self.load_threads = load_threads

    def _order(self, rng: np.random.Generator) -> list[int]:
        order = rng.permutation(len(self.refs)) if self.shuffle else np.arange(len(self.refs))
        if self.max_frames is None:
            return order.tolist()
        chosen, total = [], 0
        for index in order.tolist():
            if total >= self.max_frames:
                break
            chosen.append(index)
            total += self.refs[index].length + 1
        return chosen

    def num_frames(self) -> int:
        """Frames per epoch (from the manifests; files found unreadable later make it smaller)."""
        total = sum(ref.length + 1 for ref in self.refs if ref.path not in self.skip_log)
        return total if self.max_frames is None else min(total, self.max_frames)

    def __len__(self) -> int:
        """Batches per epoch (approximately, see :meth:`num_frames`)."""
        return math.ceil(self.num_frames() / self.batch_size)

    def batches(self, epoch: int = 0) -> Iterator[np.ndarray]:
        """
        One epoch of batches.

        :param epoch: selects the shuffling; the same epoch gives the same batches
        """
        rng = np.random.default_rng([self.seed, epoch])
        limit = self.max_frames if self.max_frames is not None else math.inf
        chunks = _chunked_loads(
            self.refs,
            self._order(rng),
            self.chunk_rollouts,
            lambda path: _load_npz(path, ("frames",))["frames"],
            self.skip_log,
            self.load_threads,
        )
        if self.prefetch:
            chunks = _prefetch(chunks)
        carry: np.ndarray | None = None
        produced = 0
        for loaded in chunks:
            arrays = [frames for _, frames in loaded]
            if carry is not None:
                arrays.append(carry)
            # (array, frame) pairs, shuffled: a gather per batch instead of concatenating the chunk.
            which = np.concatenate([np.full(len(a), i, dtype=np.int32) for i, a in enumerate(arrays)])
            where = np.concatenate([np.arange(len(a), dtype=np.int32) for a in arrays])
            if self.shuffle:
                perm = rng.permutation(len(which))
                which, where = which[perm], where[perm]
            full = len(which) // self.batch_size * self.batch_size
            for begin in range(0, full, self.batch_size):
                n = int(min(self.batch_size, limit - produced))
                produced += n
                yield _gather(arrays, which[begin : begin + n], where[begin : begin + n])
                if produced >= limit:
                    return
            carry = _gather(arrays, which[full:], where[full:]) if full < len(which) else None
        if carry is not None and produced < limit:
            yield carry[: int(min(len(carry), limit - produced))]


def _gather(arrays: list[np.ndarray], which: np.ndarray, where: np.ndarray) -> np.ndarray:
    return np.stack([arrays[i][t] for i, t in zip(which, where, strict=True)])


# --- latent series (the MDRNN's data, written by train-mdrnn's encoding pass) ---------------------------------
SERIES_KEYS = ("mu", "logvar", "actions", "rewards", "terminated")


def save_series(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    """
    Write a rollout's latent series (uncompressed ``.npz``, atomically).

    :param arrays: mu and logvar float32 (T+1, Z), actions float32 (T, A), rewards float32 (T,), terminated bool (T,)
    """
    missing = set(SERIES_KEYS) - set(arrays)
    if missing:
        raise ValueError(f"save_series: missing {sorted(missing)}")

    def write(tmp: str) -> None:
        with open(tmp, "wb") as file:
            np.savez(file, **arrays)

    atomic_write(path, write)


def load_series(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """:raises CorruptRolloutError: the file is unreadable or its arrays do not fit together"""
    arrays = _load_npz(path, SERIES_KEYS)
    t = len(arrays["actions"])
    if not (
        arrays["mu"].shape == arrays["logvar"].shape
        and len(arrays["mu"]) == t + 1
        and arrays["rewards"].shape == arrays["terminated"].shape == (t,)
    ):
        raise CorruptRolloutError(f"{path}: arrays of unexpected shapes")
    return arrays


def sequence_starts(length: int, seq_len: int, offset: int = 0) -> range:
    """
    First steps of the non-overlapping length-``seq_len`` windows of a ``length``-step rollout, from ``offset``.
    A window [s, s + seq_len) of steps uses frames s .. s + seq_len: it always ends inside the rollout.
    """
    return range(offset, length - seq_len + 1, seq_len)


class SequenceDataset:
    """
    Batches of length-L sequences from latent series files, for the MDRNN, with flat memory.

    Each epoch visits the rollouts in random order, ``chunk_rollouts`` at a time, cuts each into
    non-overlapping windows from a random offset (so over the epochs every step is used), shuffles the
    windows of the chunk and yields batches. A window lies inside one rollout: sequences never cross
    rollout boundaries. Rollouts shorter than L steps give no window.

    A batch is a dict: ``mu``, ``logvar`` (B, L+1, Z); ``actions`` (B, L, A); ``rewards``, ``dones`` (B, L)
    float32 (dones: ``terminated``); ``rollout`` (B,) index into ``refs`` and ``start`` (B,) first step.

    :param refs: series files and their lengths
    :param seq_len: L
    :param batch_size: sequences per batch
    :param shuffle: random order and offsets (training); False: offset 0, in order (validation)
    :param chunk_rollouts: rollouts loaded and shuffled together
    :param max_sequences: at most this many sequences per epoch; None: all
    :param seed: seed of the shuffling (epoch ``e`` uses ``[seed, e]``)
    :param skip_log: where unreadable files are reported
    :param load: reads one file (default :func:`load_series`)
    """

    def __init__(
        self,
        refs: Sequence[RolloutRef],
        seq_len: int,
        batch_size: int,
        *,
        shuffle: bool = True,
        chunk_rollouts: int = 64,
        max_sequences: int | None = None,
        seed: int = 0,
        skip_log: SkipLog | None = None,
        load: Callable[[Path], dict[str, np.ndarray]] = load_series,
    ) -> None:
        if seq_len <= 0 or batch_size <= 0 or chunk_rollouts <= 0:
            raise ValueError("seq_len, batch_size and chunk_rollouts must be positive")
        self.refs = list(refs)
        self.seq_len = seq_len
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.chunk_rollouts = chunk_rollouts
        self.max_sequences = max_sequences
        self.seed = seed
        self.skip_log = skip_log if skip_log is not None else SkipLog()
        self.load = load

    def num_sequences(self) -> int:
        """Sequences per epoch at offset 0 (random offsets can give one fewer per rollout)."""
        total = sum(len(sequence_starts(ref.length, self.seq_len)) for ref in self.refs)
        return total if self.max_sequences is None else min(total, self.max_sequences)

    def __len__(self) -> int:
        return math.ceil(self.num_sequences() / self.batch_size)

    def batches(self, epoch: int = 0) -> Iterator[dict[str, np.ndarray]]:
        """One epoch of batches; the same epoch gives the same batches."""
        rng = np.random.default_rng([self.seed, epoch])
        order = rng.permutation(len(self.refs)).tolist() if self.shuffle else list(range(len(self.refs)))
        limit = self.max_sequences if self.max_sequences is not None else math.inf
        length = self.seq_len
        produced = 0
        carry: list[dict[str, np.ndarray]] = []
        for loaded in _chunked_loads(self.refs, order, self.chunk_rollouts, self.load, self.skip_log):
            windows: list[tuple[int, dict[str, np.ndarray], int]] = []
            for index, series in loaded:
                steps = len(series["actions"])
                offset = int(rng.integers(0, min(length, steps - length + 1))) if self.shuffle and steps > length else 0
                windows.extend((index, series, start) for start in sequence_starts(steps, length, offset))
            if self.shuffle:
                windows = [windows[i] for i in rng.permutation(len(windows))]
            items = carry + [self._window(index, series, start) for index, series, start in windows]
            full = len(items) // self.batch_size * self.batch_size
            for begin in range(0, full, self.batch_size):
                n = int(min(self.batch_size, limit - produced))
                if n <= 0:
                    return
                produced += n
                yield _stack(items[begin : begin + n])
            carry = items[full:]
        if carry and produced < limit:
            yield _stack(carry[: int(min(len(carry), limit - produced))])

    def _window(self, index: int, series: dict[str, np.ndarray], start: int) -> dict[str, np.ndarray]:
        end = start + self.seq_len
        return {
            "mu": series["mu"][start : end + 1],
            "logvar": series["logvar"][start : end + 1],
            "actions": series["actions"][start:end],
            "rewards": series["rewards"][start:end].astype(np.float32, copy=False),
            "dones": series["terminated"][start:end].astype(np.float32),
            "rollout": np.int64(index),
            "start": np.int64(start),
        }


def _stack(items: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {key: np.stack([item[key] for item in items]) for key in items[0]}


# --------------------------------------------------------------------------------------------------------------
# Benchmark
# --------------------------------------------------------------------------------------------------------------
def bench_collection(workers: int, rollouts: int, max_steps: int, stock_env: bool = False) -> dict[str, float]:
    """
    Collect Brownian rollouts into a temporary folder and measure them.

    :param workers: worker processes
    :param rollouts: number of rollouts
    :param max_steps: steps per rollout
    :param stock_env: stock CarRacing-v3 instead of the fast one
    :return: ``frames_per_s`` (worker start-up included), ``bytes_per_frame`` on disk, ``seconds``, ``frames``
    """
    with tempfile.TemporaryDirectory(prefix="sb3wm-bench-collect-") as tmp:
        summary = collect_rollouts(
            CollectConfig(
                out=tmp,
                rollouts=rollouts,
                workers=workers,
                max_steps=max_steps,
                stock_env=stock_env,
                progress=False,
            )
        )
    return {
        "workers": float(summary.workers),
        "frames": float(summary.frames),
        "seconds": summary.seconds,
        "frames_per_s": summary.frames_per_s,
        "bytes_per_frame": summary.bytes_per_frame,
    }


__all__ = [
    "BROWNIAN_SIGMA",
    "BrownianPolicy",
    "CollectConfig",
    "CollectSummary",
    "CorruptRolloutError",
    "CorruptRolloutWarning",
    "FrameDataset",
    "FrameRecorder",
    "Rollout",
    "RolloutRef",
    "RolloutWorkerError",
    "SequenceDataset",
    "SkipLog",
    "bench_collection",
    "collect_rollouts",
    "load_series",
    "open_rollout_dirs",
    "read_manifest",
    "read_meta",
    "rollout_name",
    "save_series",
    "sequence_starts",
    "split_rollouts",
]
