"""
Streaming datasets over rollout folders, never holding more than a chunk of rollouts in memory:
:class:`FrameDataset` (VAE) loads ``chunk_rollouts`` random rollouts at a time and yields shuffled batches of
their frames; :class:`SequenceDataset` (MDRNN) does the same with length-L sequences of latent series, cut inside
one rollout each (the series files of :func:`save_series`).
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_worldmodel.data.rollouts import CorruptRolloutError, RolloutRef, SkipLog, _load_npz
from sb3_worldmodel.files import atomic_write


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
