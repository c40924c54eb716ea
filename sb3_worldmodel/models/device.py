"""The torch device every command trains and runs on: one rule for ``--device`` everywhere."""

from __future__ import annotations

import torch

from sb3_worldmodel.errors import UserError


def resolve_device(device: str | torch.device) -> torch.device:
    """
    ``"auto"`` -> CUDA when available, else CPU; any other name is checked.

    :raises UserError: an unknown device, or CUDA asked for but not available
    """
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise UserError(f"--device: {device!r} is not a torch device (try auto, cpu, cuda, cuda:1)") from exc
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"--device {device}: CUDA is not available on this machine (use auto or cpu)")
    return resolved
