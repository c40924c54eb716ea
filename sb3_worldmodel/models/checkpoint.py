"""One-file checkpoints that load with ``torch.load(weights_only=True)`` and fail with a clear message."""

from __future__ import annotations

import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from sb3_worldmodel.errors import CheckpointError
from sb3_worldmodel.files import atomic_write

FORMAT = "sb3-worldmodel"
FORMAT_VERSION = 1


def save_checkpoint(path: str | os.PathLike, kind: str, payload: dict[str, Any]) -> None:
    """
    Write ``payload`` (plain Python values and tensors only) as a checkpoint of the given ``kind``.

    :param kind: what the file holds, checked on load ("world_model", "vae", ...)
    """
    from sb3_worldmodel._version import __version__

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
