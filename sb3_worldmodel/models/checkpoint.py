"""One-file checkpoints that load with ``torch.load(weights_only=True)`` and fail with a clear message."""

from __future__ import annotations

import hashlib
import os
import pickle
import zipfile
from typing import Any

import torch

from sb3_worldmodel.errors import CheckpointError
from sb3_worldmodel.files import atomic_write, not_a_file, resolve_path
from sb3_worldmodel.models.device import resolve_device

FORMAT = "sb3-worldmodel"
FORMAT_VERSION = 2
"""2: the content carries ``content_sha256`` (verified on load); version-1 files load without that check."""
HASH_KEY = "content_sha256"


def _feed(digest, value: Any) -> None:
    if isinstance(value, torch.Tensor):
        tensor = value.detach().cpu().contiguous()
        digest.update(f"T{tensor.dtype}{tuple(tensor.shape)}:".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().data)
    elif isinstance(value, dict):
        digest.update(f"D{len(value)}:".encode())
        for key in sorted(value, key=repr):
            digest.update(f"{key!r}=".encode())
            _feed(digest, value[key])
    elif isinstance(value, (list, tuple)):
        digest.update(f"L{len(value)}:".encode())
        for item in value:
            _feed(digest, item)
    else:
        digest.update(f"V{value!r};".encode())


def content_sha256(content: dict[str, Any]) -> str:
    """SHA-256 of a checkpoint's content: every tensor's bytes, dtype and shape, every other value; not the hash."""
    digest = hashlib.sha256()
    _feed(digest, {key: value for key, value in content.items() if key != HASH_KEY})
    return digest.hexdigest()


def _to_device(value: Any, device: torch.device) -> Any:
    if isinstance(value, torch.Tensor):
        return value.to(device)
    if isinstance(value, dict):
        return {key: _to_device(item, device) for key, item in value.items()}
    if isinstance(value, list):
        return [_to_device(item, device) for item in value]
    return value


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
    content[HASH_KEY] = content_sha256(content)
    atomic_write(path, lambda tmp: torch.save(content, tmp))


def load_checkpoint(path: str | os.PathLike, kind: str, device: torch.device | str = "cpu") -> dict[str, Any]:
    """
    Read a checkpoint written by :func:`save_checkpoint`, never unpickling arbitrary objects.

    The file is read onto the CPU, its content hash checked, then its tensors are moved to ``device``.

    :raises CheckpointError: the file is missing, not a checkpoint, truncated, corrupted (content hash), of a newer
        format or another kind
    :raises UserError: ``device`` is unknown or unavailable (CUDA on a machine without it)
    """
    path = resolve_path(path)
    label = f"{kind.replace('_', '-')} checkpoint '{path}'"
    target = resolve_device(device)
    if reason := not_a_file(path):
        raise CheckpointError(f"{label}: {reason}")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{label}: not a PyTorch checkpoint file (truncated, or some other file)")
    try:
        content = torch.load(path, map_location="cpu", weights_only=True)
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
    if version >= 2 and content.get(HASH_KEY) != content_sha256(content):
        raise CheckpointError(f"{label}: weights corrupted (the content does not match its sha256); write it again")
    if content.get("kind") != kind:
        raise CheckpointError(f"{label}: holds a {content.get('kind')!r}, expected a {kind!r}")
    return content if target.type == "cpu" else _to_device(content, target)
