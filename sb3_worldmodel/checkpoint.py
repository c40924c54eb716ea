"""Files on disk: atomic writes, hashes, YAML settings, and one-file checkpoints that load with
``torch.load(weights_only=True)`` and fail with a clear message."""

from __future__ import annotations

import hashlib
import os
import pickle
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import torch

from sb3_worldmodel.errors import CheckpointError, UserError

FORMAT = "sb3-worldmodel"
FORMAT_VERSION = 1


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()


def atomic_write(path: str | os.PathLike, write) -> None:
    """Call ``write(tmp_path)``, then rename the temporary file onto ``path``: readers never see half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    os.chmod(tmp, _FILE_MODE)  # mkstemp makes it owner-only; give it the mode a plain open() would
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_yaml(path: str | os.PathLike) -> dict[str, Any]:
    """
    A YAML file of settings as a dict (empty for an empty file).

    :raises UserError: missing file, invalid YAML, or not a mapping
    """
    import yaml

    path = Path(path)
    if not path.is_file():
        raise UserError(f"config '{path}': no such file")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise UserError(f"config '{path}': not valid YAML ({str(exc).splitlines()[0]})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise UserError(f"config '{path}': expected a mapping of setting: value, got {type(data).__name__}")
    return data


def save_checkpoint(path: str | os.PathLike, kind: str, payload: dict[str, Any]) -> None:
    """
    Write ``payload`` (plain Python values and tensors only) as a checkpoint of the given ``kind``.

    :param kind: what the file holds, checked on load ("world_model", "vae", ...)
    """
    from sb3_worldmodel import __version__

    content = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "package_version": __version__,
    }
    content.update(payload)
    atomic_write(path, lambda tmp: torch.save(content, tmp))


def load_checkpoint(path: str | os.PathLike, kind: str, device: torch.device | str = "cpu") -> dict[str, Any]:
    """
    Read a checkpoint written by :func:`save_checkpoint`, never unpickling arbitrary objects.

    :raises CheckpointError: the file is missing, not a checkpoint, truncated, of a newer format or another kind
    """
    path = Path(path)
    label = f"{kind.replace('_', '-')} checkpoint '{path}'"
    if not path.is_file():
        raise CheckpointError(f"{label}: no such file")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{label}: not a PyTorch checkpoint file (truncated, or some other file)")
    try:
        content = torch.load(path, map_location=device, weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, EOFError, zipfile.BadZipFile, OSError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CheckpointError(f"{label}: unreadable or truncated ({reason})") from exc
    if not isinstance(content, dict) or content.get("format") != FORMAT:
        raise CheckpointError(f"{label}: not an {FORMAT} checkpoint (a foreign PyTorch file)")
    version = content.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(
            f"{label}: format version {version} is newer than this sb3-worldmodel reads ({FORMAT_VERSION}); "
            "upgrade sb3-worldmodel"
        )
    if content.get("kind") != kind:
        raise CheckpointError(f"{label}: holds a {content.get('kind')!r}, expected a {kind!r}")
    return content
