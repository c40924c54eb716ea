"""
`sb3-wm curves`: learning curves of agent folders (env steps against mean return, the paper's Fig. 5 style) and
the env steps each needed to first reach a score on its model-selection episodes.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sb3_worldmodel.agents.folder import read_agent_info
from sb3_worldmodel.agents.registry import TITLES
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import atomic_write, resolve_path


@dataclass(frozen=True)
class LearningCurve:
    """One agent's training progress, read from its folder."""

    label: str
    """The folder's name and algorithm."""
    unit: str
    """What ``steps`` count: "env steps" (training env steps: SB3's timesteps, CMA-ES's training episodes' frames),
    or "generations" (a CMA-ES run begun before its CSVs counted env steps)."""
    steps: np.ndarray
    """Where each model-selection check ran."""
    selection_mean: np.ndarray
    """Mean return of each check (deterministic, on the selection seeds)."""
    train_steps: np.ndarray
    """Where each training episode (SB3) or generation (CMA-ES) ended."""
    train_returns: np.ndarray
    """Training episode returns (SB3; exploration on, shaping applied) or each generation's mean (CMA-ES)."""

    def first_reaching(self, score: float) -> int | None:
        """Steps at the first check whose mean reached ``score`` (None: never)."""
        reached = np.flatnonzero(self.selection_mean >= score)
        return int(self.steps[reached[0]]) if reached.size else None


def _columns(path: Path, *names: str) -> list[np.ndarray]:
    if not path.is_file():
        return [np.zeros(0) for _ in names]
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    try:
        return [np.array([float(row[name]) for row in rows]) for name in names]
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"'{path}': not a CSV with columns {', '.join(names)} ({exc})") from None


def _has_column(path: Path, name: str) -> bool:
    """Whether every row of the CSV at ``path`` has a value for ``name`` (runs begun by older versions lack some)."""
    if not path.is_file():
        return False
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    return bool(rows) and all(row.get(name) not in (None, "") for row in rows)


def read_learning_curve(agent_dir: str | os.PathLike) -> LearningCurve:
    """
    The curve of one agent folder: ``selection.csv`` and ``episodes.csv`` (SB3) or ``generations.csv`` (CMA-ES).

    :raises UserError: not an agent folder, or unreadable CSVs
    """
    folder = resolve_path(agent_dir)
    info = read_agent_info(folder)
    label = f"{folder.name} ({TITLES[info['algo']]})"
    if info["algo"] == "cmaes":
        selection, generations = folder / "selection.csv", folder / "generations.csv"
        counted = all(_has_column(path, "env_steps") for path in (selection, generations))
        unit, x = ("env steps", "env_steps") if counted else ("generations", "generation")
        steps, mean = _columns(selection, x, "mean")
        train_steps, train_returns = _columns(generations, x, "mean")
        return LearningCurve(label, unit, steps, mean, train_steps, train_returns)
    steps, mean = _columns(folder / "selection.csv", "timesteps", "mean")
    train_steps, train_returns = _columns(folder / "episodes.csv", "timesteps", "return")
    return LearningCurve(label, "env steps", steps, mean, train_steps, train_returns)


def plot_learning_curves(
    curves: list[LearningCurve], path: str | os.PathLike, threshold: float | None = 800.0, window: int = 20
) -> Path:
    """
    One panel per unit (env steps, generations): each agent's model-selection means as markers and line, its
    training returns as a rolling mean of ``window`` episodes, and ``threshold`` as a dashed line.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    units = sorted({curve.unit for curve in curves})
    fig, axes = plt.subplots(1, len(units), figsize=(7 * len(units), 4.5), squeeze=False)
    for ax, unit in zip(axes[0], units, strict=True):
        for curve in (c for c in curves if c.unit == unit):
            (line,) = ax.plot(curve.steps, curve.selection_mean, marker="o", label=f"{curve.label}: selection")
            if curve.train_returns.size:
                kernel = np.ones(min(window, curve.train_returns.size)) / min(window, curve.train_returns.size)
                rolling = np.convolve(curve.train_returns, kernel, mode="valid")
                ax.plot(
                    curve.train_steps[len(curve.train_steps) - len(rolling) :],
                    rolling,
                    color=line.get_color(),
                    alpha=0.35,
                    label=f"{curve.label}: training (rolling {len(kernel)})",
                )
        if threshold is not None:
            ax.axhline(threshold, color="gray", linestyle="--", linewidth=1)
        ax.set(xlabel=unit, ylabel="mean return", title=f"Learning curves ({unit})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path
