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
from sb3_worldmodel.agents.registry import ALGORITHMS
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import atomic_write, resolve_path


@dataclass(frozen=True)
class LearningCurve:
    """One agent's training progress, read from its folder."""

    label: str
    """The folder's name and algorithm."""
    unit: str
    """What ``steps`` count: "env steps" (training env steps: SB3's timesteps, CMA-ES's training episodes' frames),
    "decisions (N frames each)" (an SB3 agent that holds each action for N frames: its timesteps are decisions), or
    "generations" (a CMA-ES run begun before its CSVs counted env steps)."""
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


def _rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def _columns(path: Path, rows: list[dict[str, str]], *names: str) -> list[np.ndarray]:
    """The ``names`` columns of ``rows`` (read from ``path``) as float arrays."""
    try:
        return [np.array([float(row[name]) for row in rows]) for name in names]
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"'{path}': not a CSV with columns {', '.join(names)} ({exc})") from None


def read_learning_curve(agent_dir: str | os.PathLike) -> LearningCurve:
    """
    The curve of one agent folder: ``selection.csv`` and ``episodes.csv`` (SB3) or ``generations.csv`` (CMA-ES).

    :raises UserError: not an agent folder, or unreadable CSVs
    """
    folder = resolve_path(agent_dir)
    info = read_agent_info(folder)
    record = ALGORITHMS[info["algo"]]
    label = f"{folder.name} ({record.title})"
    if record.training_log == "generations.csv":
        selection, generations = folder / "selection.csv", folder / "generations.csv"
        checks, gens = _rows(selection), _rows(generations)
        # a run begun before env steps were counted lacks them in some rows (or the column): drawn per generation
        counted = bool(checks and gens) and all(row.get("env_steps") for row in (*checks, *gens))
        unit, x = ("env steps", "env_steps") if counted else ("generations", "generation")
        steps, mean = _columns(selection, checks, x, "mean")
        train_steps, train_returns = _columns(generations, gens, x, "mean")
        return LearningCurve(label, unit, steps, mean, train_steps, train_returns)
    selection, episodes = folder / "selection.csv", folder / "episodes.csv"
    steps, mean = _columns(selection, _rows(selection), "timesteps", "mean")
    train_steps, train_returns = _columns(episodes, _rows(episodes), "timesteps", "return")
    repeat = int(info.get("action_repeat", 1))
    unit = "env steps" if repeat == 1 else f"decisions ({repeat} frames each)"
    return LearningCurve(label, unit, steps, mean, train_steps, train_returns)


def plot_learning_curves(
    curves: list[LearningCurve], path: str | os.PathLike, threshold: float | None = 800.0, window: int = 20
) -> Path:
    """
    One panel per unit (env steps, decisions, generations): each agent's model-selection means as markers and line, its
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
        ax.set(xlabel=unit, ylabel="mean return", title=f"Learning curves against {unit}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path
