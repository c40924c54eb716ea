"""`sb3-wm report RUN_DIR`: Table I beside the paper's numbers, Figs. 4-5, reconstructions, time per stage."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from sb3_worldmodel.agents.registry import ALGORITHMS
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import atomic_write

ALGOS = tuple(ALGORITHMS)
"""Rows of Table I: CMA-ES, then the SB3 algorithms alphabetically (the paper's order: CMA-ES, DDPG, PPO)."""
COLUMNS = ("baseline", "wm1", "wm2")
ALGO_NAMES = {name: record.title for name, record in ALGORITHMS.items()}
COLUMN_NAMES = {"baseline": "baseline", "wm1": "WM1", "wm2": "WM2"}
# Table I of "World Models for Deep Reinforcement Learning" (CarRacing-v0, 100 trials).
PAPER_TABLE = {
    "cmaes": ("-46 ± 13", "632 ± 184", "825 ± 150"),
    "ddpg": ("845 ± 167", "710 ± 206", "842 ± 78"),
    "ppo": ("153 ± 137", "739 ± 186", "812 ± 158"),
}
HA_SCHMIDHUBER = "906 ± 21"


def agent_folder(algo: str, column: str) -> str:
    """Name of the agent folder (under RUN_DIR/agents) behind one cell of Table I."""
    if column == "baseline":
        return f"{algo}-{ALGORITHMS[algo].baseline_column}"
    return f"{algo}-{column}"


def read_eval(agent_dir: Path) -> dict[str, Any] | None:
    """The agent's eval.json, or None when it has not been evaluated."""
    path = agent_dir / "eval.json"
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"evaluation '{path}': not valid JSON ({exc})") from None


def read_csv(path: Path) -> dict[str, np.ndarray]:
    """Columns of a numeric CSV with a header row (empty arrays when the file has no rows)."""
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    if not rows:
        return {}
    return {key: np.array([float(row[key]) for row in rows]) for key in rows[0]}


def _cell(result: dict[str, Any] | None) -> str:
    if result is None:
        return "not run"
    returns = np.asarray(result["returns"], dtype=float)
    return f"{returns.mean():.0f} ± {returns.std():.0f} (n={len(returns)})"


def table_one(run_dir: Path) -> list[list[str]]:
    """Rows of Table I: agent, then for each column our result and the paper's. The paper's three agents always
    have a row; the other algorithms only where this run evaluated them."""
    rows = []
    for algo in ALGOS:
        results = [read_eval(run_dir / "agents" / agent_folder(algo, column)) for column in COLUMNS]
        if algo not in PAPER_TABLE and all(result is None for result in results):
            continue
        cells = [ALGO_NAMES[algo]]
        for index, result in enumerate(results):
            cells += [_cell(result), PAPER_TABLE[algo][index] if algo in PAPER_TABLE else "-"]
        rows.append(cells)
    return rows


def _figure_cmaes(run_dir: Path, path: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = []
    for column in COLUMNS:
        csv_path = run_dir / "agents" / agent_folder("cmaes", column) / "generations.csv"
        if csv_path.is_file() and (data := read_csv(csv_path)):
            curves.append((column, data))
    if not curves:
        return False
    fig, ax = plt.subplots(figsize=(7, 4))
    for column, data in curves:
        (line,) = ax.plot(data["generation"], data["best"], label=f"{COLUMN_NAMES[column]} best")
        ax.plot(data["generation"], data["mean"], "--", color=line.get_color(), label=f"{COLUMN_NAMES[column]} mean")
    ax.set(xlabel="generation", ylabel="return", title="CMA-ES: best and mean return per generation (Fig. 4)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save_figure(fig, path)
    return True


def _figure_training(run_dir: Path, path: Path, window: int = 100) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = []
    for algo in (name for name in ALGOS if ALGORITHMS[name].training_log == "episodes.csv"):
        curves = []
        for column in COLUMNS:
            csv_path = run_dir / "agents" / agent_folder(algo, column) / "episodes.csv"
            if csv_path.is_file() and (data := read_csv(csv_path)):
                curves.append((column, data))
        if curves:
            panels.append((algo, curves))
    if not panels:
        return False
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4), squeeze=False)
    for ax, (algo, curves) in zip(axes[0], panels, strict=True):
        for column, data in curves:
            returns = data["return"]
            episodes = np.arange(1, len(returns) + 1)
            (line,) = ax.plot(episodes, returns, alpha=0.25)
            rolling = np.array([returns[max(0, i - window + 1) : i + 1].mean() for i in range(len(returns))])
            ax.plot(episodes, rolling, color=line.get_color(), label=f"{COLUMN_NAMES[column]} (rolling {window})")
        ax.set(xlabel="training episode", ylabel="return", title=f"{ALGO_NAMES[algo]} training returns (Fig. 5)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    _save_figure(fig, path)
    return True


def _figure_returns(run_dir: Path, path: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = []
    for algo in ALGOS:
        for column in COLUMNS:
            result = read_eval(run_dir / "agents" / agent_folder(algo, column))
            if result is not None:
                results.append((f"{ALGO_NAMES[algo]} {COLUMN_NAMES[column]}", np.asarray(result["returns"], float)))
    if not results:
        return False
    columns = min(3, len(results))
    rows = -(-len(results) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 3 * rows), squeeze=False)
    low = min(r.min() for _, r in results)
    high = max(max(r.max() for _, r in results), 900.0)
    bins = np.linspace(min(low, 0.0), high, 31)
    for ax, (name, returns) in zip(axes.flat, results, strict=False):
        ax.hist(returns, bins=bins, color="tab:blue", alpha=0.8)
        ax.axvline(returns.mean(), color="black", lw=1, label=f"mean {returns.mean():.0f}")
        ax.axvline(900, color="tab:red", lw=1, ls="--", label="solved (900)")
        ax.set(title=f"{name} (n={len(returns)})", xlabel="episode return", ylabel="episodes")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(results) :]:
        ax.axis("off")
    fig.tight_layout()
    _save_figure(fig, path)
    return True


def best_agent(run_dir: Path) -> tuple[str, float] | None:
    """The evaluated agent folder of the run with the highest mean return, and that mean."""
    best = None
    for algo in ALGOS:
        for column in COLUMNS:
            name = agent_folder(algo, column)
            result = read_eval(run_dir / "agents" / name)
            if result is not None:
                mean = float(np.mean(result["returns"]))
                if best is None or mean > best[1]:
                    best = (name, mean)
    return best


def _save_figure(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)


def read_stages(run_dir: Path) -> list[dict[str, Any]]:
    """Records of the pipeline's completed stages, in the order they finished."""
    folder = run_dir / "stages"
    records = [json.loads(p.read_text()) for p in folder.glob("*.json")] if folder.is_dir() else []
    return sorted(records, key=lambda record: record.get("finished", 0))


def write_report(run_dir: str | os.PathLike) -> Path:
    """
    Write ``RUN_DIR/report.md`` and its figures under ``RUN_DIR/figures``.

    :return: the report's path
    :raises UserError: RUN_DIR is not a pipeline run folder
    """
    run_dir = Path(run_dir)
    if not (run_dir / "agents").is_dir():
        raise UserError(f"run folder '{run_dir}': no agents/ inside (not a folder written by sb3-wm pipeline)")
    figures = run_dir / "figures"
    figures.mkdir(exist_ok=True)
    lines = [f"# Report: {run_dir.name}", ""]
    config = run_dir / "config.json"
    if config.is_file():
        preset = json.loads(config.read_text()).get("preset")
        lines += [f"Preset: `{preset}`. Configuration: `config.json`.", ""]
    lines += [
        "## Table I (mean ± std of the evaluation episodes; the paper's numbers beside ours)",
        "",
        "| agent | baseline | paper | WM1 | paper | WM2 | paper |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += ["| " + " | ".join(row) + " |" for row in table_one(run_dir)]
    lines += [
        "",
        "Baselines: CMA-ES on an untrained world model (Experiment 1); PPO and DDPG on 64x64x2 grayscale pixels "
        f"(Experiment 4). The paper evaluated on CarRacing-v0, this run on CarRacing-v3. Ha & Schmidhuber: "
        f"{HA_SCHMIDHUBER} (CMA-ES, population 64 x 16 trials).",
        "",
    ]
    best = best_agent(run_dir)
    video = run_dir / "videos" / "best.mp4"
    if best is not None:
        lines += [f"Best agent: `agents/{best[0]}` ({best[1]:.0f} mean over its evaluation episodes)."]
        if video.is_file():
            lines += [
                f"[Video of one of its episodes](videos/{video.name}): the real frame, the VAE's reconstruction and "
                f"the MDN-RNN's predicted next frame (`sb3-wm play {run_dir}/agents/{best[0]} --video FILE`).",
            ]
        lines += [""]
    lines += [
        "## Figures",
        "",
    ]
    for title, name, draw in (
        ("CMA-ES best and mean return per generation (Fig. 4)", "fig4_cmaes.png", _figure_cmaes),
        ("SB3 agents' training returns, rolling 100 average (Fig. 5)", "fig5_training.png", _figure_training),
        ("Per-episode returns of each agent's evaluation", "returns_histograms.png", _figure_returns),
    ):
        if draw(run_dir, figures / name):
            lines += [f"![{title}](figures/{name})", ""]
        else:
            lines += [f"{title}: no data in this run.", ""]
    for column in ("wm1", "wm2"):
        grid = run_dir / column / "vae.recon.png"
        if grid.is_file():
            target = figures / f"vae_reconstructions_{column}.png"
            data = grid.read_bytes()
            atomic_write(target, lambda tmp, data=data: Path(tmp).write_bytes(data))
            lines += [
                f"![{COLUMN_NAMES[column]} VAE: validation frames above, reconstructions below](figures/{target.name})",
                "",
            ]
    stages = read_stages(run_dir)
    if stages:
        lines += ["## Stages", "", "| stage | wall time | env frames |", "|---|---:|---:|"]
        for record in stages:
            frames = record.get("env_frames")
            calls = record.get("calls", 1)  # records from before the field: one call as far as they know
            resumed = f" ({calls} calls)" if calls > 1 else ""
            lines.append(
                f"| {record['stage']} | {record['seconds'] / 60:.1f} min{resumed} | "
                f"{'' if frames is None else f'{frames:,}'} |"
            )
        total = sum(record["seconds"] for record in stages)
        total_frames = sum(record.get("env_frames") or 0 for record in stages)
        lines += [f"| total | {total / 60:.1f} min | {total_frames:,} |", ""]
    path = run_dir / "report.md"
    text = "\n".join(lines)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))
    return path
