"""Small file utilities: atomic writes, hashes, JSON and YAML files."""

from __future__ import annotations

import hashlib
import importlib.resources
import json
import os
import tempfile
from pathlib import Path
from typing import Any

from sb3_worldmodel.errors import UserError

TRAIN_PACKAGE = "sb3_worldmodel.train"
"""The top-level ``train/`` folder of the repository (presets, agent configs), installed as this package."""


def shipped_names(folder: str, suffix: str = ".yaml") -> list[str]:
    """Names (without ``suffix``) of the files in a folder of ``train/``, e.g. ``shipped_names("agents")``."""
    entries = importlib.resources.files(TRAIN_PACKAGE).joinpath(folder).iterdir()
    return sorted(entry.name.removesuffix(suffix) for entry in entries if entry.name.endswith(suffix))


PRETRAINED_PREFIX = "pretrained:"
PRETRAINED_ENV = "SB3WM_PRETRAINED"


PRETRAINED_PACKAGE = "sb3_worldmodel.pretrained"
"""The repository's ``pretrained/`` folder, installed as this package (in a wheel as in an editable install)."""


def pretrained_dir() -> Path:
    """
    Where ``pretrained:NAME`` looks: ``$SB3WM_PRETRAINED``, else the installed shipped models (the repository's
    ``pretrained/`` folder), else, in a checkout run without installing it, that folder beside the package.
    """
    if os.environ.get(PRETRAINED_ENV):
        return Path(os.environ[PRETRAINED_ENV])
    try:
        return Path(os.fspath(importlib.resources.files(PRETRAINED_PACKAGE)))
    except (ModuleNotFoundError, TypeError):  # not installed (TypeError: a namespace or zipped resource)
        return Path(__file__).resolve().parents[1] / "pretrained"


def pretrained_names() -> list[str]:
    """The shipped models: world models (``NAME.pt``) and agent folders (``NAME/agent.json``)."""
    folder = pretrained_dir()
    if not folder.is_dir():
        return []
    models = [p.stem for p in folder.glob("*.pt")]
    return sorted(models + [p.parent.name for p in folder.glob("*/agent.json")])


def resolve_path(path: str | os.PathLike) -> Path:
    """
    A path, or for ``pretrained:NAME`` the shipped model of that name: the world model ``pretrained/NAME.pt`` or
    the agent folder ``pretrained/NAME/``.

    :raises UserError: no shipped model has that name
    """
    text = os.fspath(path)
    if not text.startswith(PRETRAINED_PREFIX):
        return Path(path)
    name = text[len(PRETRAINED_PREFIX) :]
    folder = pretrained_dir()
    for candidate in (folder / f"{name}.pt", folder / name):
        if name and "/" not in name and candidate.exists():
            return candidate
    shipped = ", ".join(pretrained_names()) or "none"
    raise UserError(f"'{text}': no pretrained model of that name in '{folder}' (shipped: {shipped})")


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


def not_a_file(path: str | os.PathLike) -> str | None:
    """None when ``path`` is a file, else why not: "no such file" or "is a folder, not a file"."""
    path = Path(path)
    if path.is_file():
        return None
    return "is a folder, not a file" if path.is_dir() else "no such file"


def not_a_dir(path: str | os.PathLike) -> str | None:
    """None when ``path`` is a folder, else why not: "no such folder" or "is a file, not a folder"."""
    path = Path(path)
    if path.is_dir():
        return None
    return "is a file, not a folder" if path.exists() else "no such folder"


def _nearest_existing(path: Path) -> Path:
    for parent in [path, *path.parents]:
        if parent.exists():
            return parent
    return Path(".")


def _check_parent(path: Path, label: str) -> None:
    existing = _nearest_existing(path.parent)
    if not existing.is_dir():
        raise UserError(f"{label}: '{existing}' is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UserError(f"{label}: folder '{existing}' is not writable")


def check_output_file(path: str | os.PathLike, label: str) -> Path:
    """
    Check, before any work starts, that a file can be written at ``path`` (it is not a folder, no parent is
    a file, the nearest existing folder is writable).

    :param label: how the message names it, e.g. ``"out 'vae.pt'"``
    :raises UserError: one line naming the path and the problem
    """
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{label}: is a folder, expected a file path")
    if path.exists() and not os.access(path, os.W_OK):
        raise UserError(f"{label}: exists and is not writable")
    _check_parent(path, label)
    return path


def check_output_dir(path: str | os.PathLike, label: str) -> Path:
    """
    Check, before any work starts, that ``path`` is a folder that can be created or written into.

    :raises UserError: one line naming the path and the problem
    """
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise UserError(f"{label}: exists and is not a folder")
        if not os.access(path, os.W_OK | os.X_OK):
            raise UserError(f"{label}: folder is not writable")
        return path
    _check_parent(path, label)
    return path


def is_writable_dir(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a folder this process can create files in."""
    return Path(path).is_dir() and os.access(path, os.W_OK | os.X_OK)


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
    if reason := not_a_file(path):
        raise UserError(f"config '{path}': {reason}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise UserError(f"config '{path}': not valid YAML ({str(exc).splitlines()[0]})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise UserError(f"config '{path}': expected a mapping of setting: value, got {type(data).__name__}")
    return data


def write_json(path: str | os.PathLike, data: dict[str, Any]) -> None:
    """Write ``data`` as indented JSON, atomically."""
    text = json.dumps(data, indent=2, sort_keys=False) + "\n"
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))
