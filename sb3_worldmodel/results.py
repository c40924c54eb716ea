"""
``sb3-wm results``: the generated tables of ``docs/results.md``, from the study result files in ``results/``.

A generated block sits between ``<!-- results:NAME -->`` and ``<!-- /results:NAME -->``; everything else on the page
is written by hand. Rerunning on unchanged result files gives the same page, byte for byte.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import atomic_write, read_yaml
from sb3_worldmodel.stats import Interval, ScoreSummary, performance_profiles
from sb3_worldmodel.study import read_study

STUDIES_BLOCK = "studies"
SHIPPED_BLOCK = "shipped"
TABLE1_BLOCK = "table1"
PAPER_TABLE1 = {  # "World Models for Deep Reinforcement Learning", Table I: mean ± std over 100 trials, CarRacing-v0
    "cmaes": {"baseline": "-46 ± 13", "WM1": "632 ± 184", "WM2": "825 ± 150"},
    "ddpg": {"baseline": "845 ± 167", "WM1": "710 ± 206", "WM2": "842 ± 78"},
    "ppo": {"baseline": "153 ± 137", "WM1": "739 ± 186", "WM2": "812 ± 158"},
}
TABLE1_ROWS = {"cmaes": "CMA-ES", "ddpg": "DDPG", "ppo": "PPO"}
PAGES = ("docs/results.md", "README.md")
COSTS_FILE = "table1-costs.yaml"
"""Beside the result files: the measured time one run of each Table I cell not yet run takes (hours, basis)."""


def load_studies(results_dir: str | os.PathLike) -> list[tuple[Path, dict[str, Any]]]:
    """Every study result file under ``results_dir``, by file name; an unreadable one is reported and skipped."""
    found = []
    for path in sorted(Path(results_dir).glob("*.json")):
        try:
            found.append((path, read_study(path)))
        except UserError as exc:
            print(f"skipped: {exc}", file=sys.stderr)
    return found


def _frames(value: float | None) -> str:
    if value is None:
        return "?"
    return f"{value / 1e6:.2f}M" if value >= 1e6 else f"{value / 1e3:.0f}k"


def _minutes(seconds: list[float | None]) -> str:
    known = [s for s in seconds if s is not None]
    if not known:
        return "adopted"
    return f"{np.mean(known) / 60:.0f} min"


def _link(path: Path, page_dir: Path) -> str:
    """``path`` as a page in ``page_dir`` links to it."""
    return os.path.relpath(path, page_dir).replace(os.sep, "/")


def _estimate(interval: Interval, runs: int) -> str:
    # One run gives a bootstrap over runs nothing to resample: no interval, said so.
    return interval.text() if runs > 1 else f"{interval.value:.1f} (1 run)"


def studies_table(studies: list[tuple[Path, dict[str, Any]]], page_dir: Path) -> str:
    """The markdown table of every study: one row each, with links to its file."""
    lines = [
        "| study | algo | split | runs | agent env frames a run | world-model data frames | mean [95% CI] "
        "| IQM [95% CI] | run means | tracks < 600 | worst | training a run | file |",
        "|---|---|---|---:|---:|---:|---|---|---|---:|---:|---:|---|",
    ]
    for path, study in studies:
        summary = ScoreSummary.from_dict(study["summary"])
        runs = study["runs"]
        frames = [r["agent_env_frames"] for r in runs if r.get("agent_env_frames") is not None]
        wm_frames = (study.get("world_model") or {}).get("data_frames")
        link = _link(path, page_dir)
        lines.append(
            f"| {study['name']} | {study['algo']} | {study['split']} | {summary.runs} "
            f"| {_frames(np.mean(frames) if frames else None)} | {_frames(wm_frames) if study['world_model'] else '-'} "
            f"| {_estimate(summary.mean, summary.runs)} | {_estimate(summary.iqm, summary.runs)} "
            f"| {', '.join(f'{m:.1f}' for m in summary.run_means)} "
            f"| {summary.tail_share:.0%} | {summary.worst:.1f} | {_minutes([r['train_seconds'] for r in runs])} "
            f"| [{path.name}]({link}) |"
        )
    return "\n".join(lines)


def shipped_table(studies: list[tuple[Path, dict[str, Any]]], page_dir: Path) -> str:
    """The shipped agents' test-split scores, one row per study that adopts shipped agents, beside the score on the
    validation split that picked each (``pretrained/manifest.json``)."""
    from sb3_worldmodel.files import PRETRAINED_PREFIX, pretrained_dir

    manifest_path = pretrained_dir() / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {}
    lines = [
        "| agent | algorithm | test split: mean (IQM) | tracks < 600 | worst | env frames | validation, chosen on |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    ranked = sorted(studies, key=lambda item: -item[1]["summary"]["mean"]["value"])
    for path, study in ranked:
        runs = study["runs"]
        if study["split"] != "test" or not all(
            r["adopted"] and r["agent_dir"].startswith(PRETRAINED_PREFIX) for r in runs
        ):
            continue
        summary = ScoreSummary.from_dict(study["summary"])
        names = [r["agent_dir"] for r in runs]
        validation = [manifest.get(n.removeprefix(PRETRAINED_PREFIX), {}).get("score", {}).get("mean") for n in names]
        frames = [r.get("agent_env_frames") for r in runs]
        link = _link(path, page_dir)
        lines.append(
            f"| {', '.join(f'`{n}`' for n in names)} | {study['algo']} "
            f"| [{summary.mean.value:.1f} ({summary.iqm.value:.1f})]({link}) | {summary.tail_share:.0%} "
            f"| {summary.worst:.0f} | {', '.join(_frames(f) for f in frames)} "
            f"| {', '.join('?' if v is None else f'{v:.1f}' for v in validation)} |"
        )
    return "\n".join(lines)


def table1(
    studies: list[tuple[Path, dict[str, Any]]], page_dir: Path, costs: dict[str, dict[str, Any]] | None = None
) -> str:
    """The paper's Table I beside the studies that fill its cells (``sb3-wm study --table1 COLUMN``): each cell the
    mean over runs with its interval and n, the worst track; "not run" where no study fills it, with the hours one
    run takes where ``costs`` (:data:`COSTS_FILE`) has them."""
    costs = costs or {}
    cells: dict[tuple[str, str], tuple[Path, dict[str, Any]]] = {}
    for path, study in studies:
        column = study.get("table1_column")
        if column is not None and study["algo"] in PAPER_TABLE1:
            cells[(study["algo"], column)] = (path, study)
    header = "| agent | " + " | ".join(f"{c} | paper" for c in PAPER_TABLE1["ppo"]) + " |"
    lines = [header, "|---|" + "---|---:|" * len(PAPER_TABLE1["ppo"])]
    for algo, paper in PAPER_TABLE1.items():
        row = [TABLE1_ROWS[algo]]
        for column, theirs in paper.items():
            found = cells.get((algo, column))
            if found is None:
                cost = costs.get(algo, {}).get(column)
                ours = "not run" if cost is None else f"not run (one run: {cost['hours']} h here)"
            else:
                path, study = found
                summary = ScoreSummary.from_dict(study["summary"])
                link = _link(path, page_dir)
                ours = (
                    f"[{_estimate(summary.mean, summary.runs)}]({link}), n = {summary.runs}, worst {summary.worst:.0f}"
                )
            row += [ours, theirs]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def read_costs(results_dir: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """:data:`COSTS_FILE` of ``results_dir``: algo -> column -> {hours, basis} (empty when there is none).

    :raises UserError: an unreadable file, or an entry without its hours and basis
    """
    path = Path(results_dir) / COSTS_FILE
    if not path.is_file():
        return {}
    costs = read_yaml(path)
    for algo, columns in costs.items():
        if not isinstance(columns, dict):
            raise UserError(f"'{path}': {algo} must map Table I columns to their costs, got {columns!r}")
        for column, cost in columns.items():
            if algo not in PAPER_TABLE1 or column not in PAPER_TABLE1[algo]:
                raise UserError(f"'{path}': {algo} {column} is not a cell of Table I")
            if not isinstance(cost, dict) or not {"hours", "basis"} <= set(cost):
                raise UserError(f"'{path}': {algo} {column} needs hours and basis")
    return costs


def replace_block(text: str, name: str, content: str) -> str:
    """``text`` with the generated block ``name`` holding ``content`` (unchanged where it has no such block)."""
    begin, end = f"<!-- results:{name} -->", f"<!-- /results:{name} -->"
    start, stop = text.find(begin), text.find(end)
    if start < 0 or stop < start:
        return text
    return text[: start + len(begin)] + "\n" + content + "\n" + text[stop:]


def write_results_page(
    results_dir: str | os.PathLike = "results",
    doc: str | os.PathLike = PAGES[0],
    check: bool = False,
    figure: str | os.PathLike | None = "docs/figures/test_split_profiles.png",
) -> bool:
    """
    Regenerate a page's generated blocks (``studies``: every study; ``shipped``: the shipped agents; ``table1``: the
    paper's Table I) from the result files (``sb3-wm results``).

    :param check: change nothing, only report whether the page is out of date
    :param figure: also draw the performance profiles of the studies on the test split here (None or '': no figure)
    :return: whether the page changed (with ``check``: would change)
    :raises UserError: no such page, or a page without generated blocks
    """
    doc = Path(doc)
    if not doc.is_file():
        raise UserError(f"results page '{doc}': no such file")
    studies = load_studies(results_dir)
    text = doc.read_text()
    if "<!-- results:" not in text:
        raise UserError(f"results page '{doc}': no generated block (a line <!-- results:NAME --> and its end)")
    new = replace_block(text, STUDIES_BLOCK, studies_table(studies, doc.parent))
    new = replace_block(new, SHIPPED_BLOCK, shipped_table(studies, doc.parent))
    new = replace_block(new, TABLE1_BLOCK, table1(studies, doc.parent, read_costs(results_dir)))
    changed = new != text
    if check:
        return changed
    if changed:
        atomic_write(doc, lambda tmp: Path(tmp).write_text(new))
    test = {s["name"]: [r["returns"] for r in s["runs"]] for _, s in studies if s["split"] == "test"}
    lengths = {len(returns[0]) for returns in test.values()}
    if figure and test and len(lengths) == 1:
        Path(figure).parent.mkdir(parents=True, exist_ok=True)
        performance_profiles(test, np.linspace(0, 1000, 201), os.fspath(figure))
    return changed
