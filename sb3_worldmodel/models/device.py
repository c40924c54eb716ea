"""The torch device every command trains and runs on: one rule for ``--device`` everywhere."""

from __future__ import annotations

import platform
from pathlib import Path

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
        raise UserError(f"device: {device!r} is not a torch device (try auto, cpu, cuda, cuda:1)") from exc
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"device {device}: CUDA is not available on this machine (use auto or cpu)")
    return resolved


def cpu_fingerprint() -> dict[str, str]:
    """
    What decides the last bits of the world model's float sums on the CPU: the processor model and the vector
    instructions torch's kernels run (``"DEFAULT"``, ``"AVX2"``, ``"AVX512"``). Episodes replay exactly only where
    both match: elsewhere a last-bit difference in z moves an action, and a 1000-frame episode drifts apart.
    """
    model = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text(errors="replace").splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return {"model": model, "capability": torch.backends.cpu.get_cpu_capability()}
