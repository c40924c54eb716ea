"""
The on-disk rollout format. A rollout folder (what ``sb3-wm collect`` writes) holds::

    meta.json           format, preprocessing and collection settings (checked when a run resumes)
    manifest.jsonl      one JSON line per rollout: file, seed, length, return, policy
    rollout_0000042.npz one compressed file per rollout, named by its seed:
                        frames uint8 (T+1, 64, 64, 3), the frame after reset first; actions float32 (T, 3);
                        rewards float32 (T,); terminated, truncated bool (T,); seed int64 ()

Files appear under their final name only once complete. Readers open folders with :func:`open_rollout_dirs`
and split them into training and validation rollouts with :func:`split_rollouts`.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import warnings
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sb3_worldmodel.data.preprocessing import Preprocessing
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import atomic_write, not_a_dir

DATA_FORMAT = "sb3-worldmodel-rollouts"
DATA_FORMAT_VERSION = 1
META_FILE = "meta.json"
MANIFEST_FILE = "manifest.jsonl"
ROLLOUT_GLOB = "rollout_*.npz"
ACTION_DIM = 3
"""CarRacing-v3's continuous actions: steer, gas, brake."""
ROLLOUT_KEYS = ("frames", "actions", "rewards", "terminated", "truncated", "seed")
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
    def load(cls, path: str | os.PathLike, image_size: int | None = None) -> Rollout:
        """
        Read a rollout file and check its arrays (see :func:`schema_problem`).

        :param image_size: the side the frames must have (None: any square size)
        :raises CorruptRolloutError: the file is truncated, corrupt or not a rollout of this format
        """
        arrays = _load_npz(path, ROLLOUT_KEYS)
        problem = schema_problem({key: (value.shape, value.dtype) for key, value in arrays.items()}, image_size)
        if problem:
            raise CorruptRolloutError(f"{path}: {problem}")
        return cls(
            frames=arrays["frames"],
            actions=arrays["actions"],
            rewards=arrays["rewards"],
            terminated=arrays["terminated"],
            truncated=arrays["truncated"],
            seed=int(arrays["seed"]),
        )


def schema_problem(arrays: dict[str, tuple[tuple[int, ...], np.dtype]], image_size: int | None = None) -> str | None:
    """
    What is wrong with a rollout's arrays, given their (shape, dtype), or None: frames uint8 (T+1, S, S, 3),
    actions float32 (T, 3), rewards float32 (T,), terminated and truncated bool (T,), seed an integer scalar.

    :param image_size: S (None: any)
    """
    missing = [key for key in ROLLOUT_KEYS if key not in arrays]
    if missing:
        return f"no {', '.join(missing)} array"

    def describe(key: str) -> str:
        shape, dtype = arrays[key]
        return f"{key} {np.dtype(dtype)} {tuple(shape)}"

    (frames_shape, frames_dtype), (actions_shape, actions_dtype) = arrays["frames"], arrays["actions"]
    if len(actions_shape) != 2 or actions_shape[1] != ACTION_DIM or np.dtype(actions_dtype) != np.float32:
        return f"{describe('actions')}, expected float32 (T, {ACTION_DIM})"
    t = actions_shape[0]
    side = image_size if image_size is not None else (frames_shape[1] if len(frames_shape) == 4 else -1)
    expected_frames = (t + 1, side, side, 3)
    if tuple(frames_shape) != expected_frames or np.dtype(frames_dtype) != np.uint8:
        return f"{describe('frames')}, expected uint8 {expected_frames}"
    for key, dtype in (("rewards", np.float32), ("terminated", np.bool_), ("truncated", np.bool_)):
        shape, actual = arrays[key]
        if tuple(shape) != (t,) or np.dtype(actual) != dtype:
            return f"{describe(key)}, expected {np.dtype(dtype)} ({t},)"
    shape, dtype = arrays["seed"]
    if tuple(shape) != () or np.dtype(dtype).kind not in "iu":
        return f"{describe('seed')}, expected an integer scalar"
    return None


def npz_headers(path: str | os.PathLike) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """
    The (shape, dtype) of every array of an ``.npz`` file, read from the array headers alone (cheap).

    :raises CorruptRolloutError: the file is not a readable ``.npz``
    """
    headers = {}
    try:
        with zipfile.ZipFile(path) as archive:
            for name in archive.namelist():
                if not name.endswith(".npy"):
                    continue
                with archive.open(name) as member:
                    major, _ = np.lib.format.read_magic(member)
                    read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
                    shape, _, dtype = read(member)
                headers[name[: -len(".npy")]] = (shape, dtype)
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CorruptRolloutError(f"{path}: unreadable ({reason})") from exc
    return headers


def check_rollout_file(path: str | os.PathLike, image_size: int | None = None) -> int:
    """
    Check a rollout file's arrays from their headers (shapes, dtypes, lengths) without reading them.

    :return: its number of steps T
    :raises CorruptRolloutError: unreadable, or arrays of the wrong shapes or types (the message says which)
    """
    headers = npz_headers(path)
    problem = schema_problem(headers, image_size)
    if problem:
        raise CorruptRolloutError(f"{path}: {problem}")
    return int(headers["actions"][0][0])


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
    if reason := not_a_dir(data_dir):
        raise UserError(f"data folder '{data_dir}': {reason}")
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


def manifest_entry(rollout: Rollout, policy: str) -> dict[str, Any]:
    return {
        "file": rollout_name(rollout.seed),
        "seed": rollout.seed,
        "length": rollout.length,
        "return": round(float(rollout.rewards.sum(dtype=np.float64)), 4),
        "terminated": bool(rollout.terminated.any()),
        "policy": policy,
    }


def write_manifest(data_dir: Path, entries: dict[str, dict[str, Any]]) -> None:
    lines = "".join(json.dumps(entries[name]) + "\n" for name in sorted(entries))
    path = data_dir / MANIFEST_FILE
    if path.is_file() and path.read_text() == lines:
        return
    atomic_write(data_dir / MANIFEST_FILE, lambda tmp: Path(tmp).write_text(lines))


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
        raise UserError("data_dirs: no rollout folder given")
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
        paths = sorted(data_dir.glob(ROLLOUT_GLOB))
        found = 0
        image_size = meta["preprocessing"].get("image_size") if isinstance(meta.get("preprocessing"), dict) else None
        for path in paths:
            try:
                length = check_rollout_file(path, image_size)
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
        raise UserError(f"val_fraction: must be in [0, 1), got {val_fraction}")
    if val_fraction == 0:
        return list(refs), []
    if len(refs) < 2:
        raise UserError(f"val_fraction {val_fraction}: needs at least 2 rollouts, found {len(refs)}")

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
