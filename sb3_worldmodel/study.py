"""
``sb3-wm study``: one recipe trained N times, each run scored on the test split, summarised over runs (rliable).

A study folder holds one agent folder per run (``run-SEED/``), each run's evaluation (``run-SEED.test.json``) and
the study's result file (``study.json``): per-run returns on the same tracks, env frames (agent training and
world-model data counted apart), wall time, CPU kind, torch threads, commit and command, and the summary of
:mod:`sb3_worldmodel.stats`. Every step resumes: rerun the same command and finished runs are read, not redone.
Runs train one after another here, or one per Ray task on a cluster (``backend="ray"``). Existing agent folders
can be adopted as runs instead of training them.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from sb3_worldmodel._version import __version__
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import check_output_dir, check_output_file, file_sha256, read_yaml, resolve_path, write_json
from sb3_worldmodel.parallel.backend import BackendConfig
from sb3_worldmodel.seeds import TEST, TRAINING, get_split
from sb3_worldmodel.stats import ScoreSummary, summarize

STUDY_FORMAT = "sb3-worldmodel-study"
STUDY_FORMAT_VERSION = 1
STUDY_FILE = "study.json"
TABLE1_COLUMNS = ("baseline", "WM1", "WM2")
"""The columns of the paper's Table I: pixels, the first world model, the world model of iteration 2."""
RUN_TASK_TIMEOUT = 7 * 24 * 3600.0
"""Ray: seconds a whole training run may take before it is counted as failed (a week)."""


@dataclass
class StudyConfig:
    """One recipe, N independent runs, each scored on one split (``sb3-wm study``)."""

    recipe: str | dict[str, Any]
    """Agent config: a shipped name (``train/agents/NAME.yaml``) or a YAML file, whose ``algo`` key names the
    algorithm, or a dict of settings (then ``algo`` must be given)."""
    out: str
    """Study folder: one agent folder per run, their evaluations and ``study.json``."""
    world_model: str | None = None
    """World-model checkpoint (or ``pretrained:NAME``) the agents read; None with ``pixels``."""
    pixels: bool = False
    """Pixel baselines instead of a world model (SB3 algorithms)."""
    algo: str | None = None
    """Algorithm; None: the recipe's ``algo`` key."""
    runs: int = 3
    """Independent training runs."""
    first_seed: int = 0
    """Trained runs take the seeds first_seed, first_seed + 1, ... that no adopted run has."""
    episodes: int = 100
    """Evaluation episodes per run, the first of ``split``."""
    split: str = TEST.name
    """Split the runs are scored on: ``test`` (reporting) or ``validation`` (choosing)."""
    adopt: list[str] = field(default_factory=list)
    """Existing agent folders taken as the first runs (in order) instead of training them."""
    name: str | None = None
    """The study's name in its result file; None: ``RECIPE on WORLD_MODEL`` (or ``on pixels``)."""
    table1_column: str | None = None
    """The cell of the paper's Table I this study fills, in the row of its algorithm: ``baseline`` (pixels),
    ``WM1`` or ``WM2``; None: no cell (a recipe beyond the paper)."""
    result: str | None = None
    """Also write the result file here (e.g. the repository's ``results/``); None: only ``out/study.json``."""
    eval_max_episode_steps: int | None = None
    """Cut evaluation episodes after this many steps, for quick trials; None: full episodes, as reported."""
    eval_workers: int | None = None
    """Evaluation worker processes (None: one per core)."""
    backend: str = "process"
    """``process``: runs one after another on this machine; ``ray``: one Ray task per run."""
    ray_address: str | None = None
    """Ray: the cluster to join (None: ``$RAY_ADDRESS``, else a local Ray instance)."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """Config fields that win over the recipe (e.g. ``timesteps``), as ``sb3-wm train`` flags do."""
    device: str = "auto"
    """Torch device of training ("auto": CUDA when available)."""
    progress_bar: bool = True
    """Progress display of each training run and evaluation."""

    def __post_init__(self) -> None:
        if (self.world_model is None) == (not self.pixels):
            raise UserError("world_model or pixels: give one, not both or neither")
        if self.runs < 1:
            raise UserError(f"runs must be >= 1, got {self.runs}")
        if self.first_seed < 0:
            raise UserError(f"first_seed must be >= 0, got {self.first_seed}")
        if len(self.adopt) > self.runs:
            raise UserError(f"{len(self.adopt)} folders to adopt but only {self.runs} runs")
        get_split(self.split).seeds(self.episodes)
        if self.table1_column not in (None, *TABLE1_COLUMNS):
            raise UserError(f"table1_column: {self.table1_column!r} is not one of {', '.join(TABLE1_COLUMNS)}")
        BackendConfig(self.backend, self.ray_address)  # its errors, now
        from sb3_worldmodel.agents.registry import check_algo

        if self.algo is None:
            if isinstance(self.recipe, dict):
                raise UserError("a study of a dict of settings needs its algo")
            self.algo = recipe_algo(self.recipe)
        check_algo(self.algo)

    def title(self) -> str:
        on = "pixels" if self.pixels else os.fspath(self.world_model).removeprefix("pretrained:")
        recipe = self.algo if isinstance(self.recipe, dict) else Path(self.recipe).stem
        return self.name or f"{recipe} on {on}"


def recipe_algo(recipe: str) -> str:
    """
    The algorithm a recipe is for: its YAML's ``algo`` key.

    :raises UserError: no such recipe, or one without an ``algo`` key
    """
    from sb3_worldmodel.agents.registry import ALGOS, packaged_config

    settings = read_yaml(packaged_config(recipe))
    algo = settings.get("algo")
    if algo is None:
        raise UserError(f"recipe '{recipe}': no algo key; pass algo ({', '.join(ALGOS)})")
    return str(algo)


@dataclass
class RunRecord:
    """One training run of a study and its evaluation."""

    seed: int
    agent_dir: str
    adopted: bool
    train_seconds: float | None
    """Wall time of training, summed over the calls that worked on it; None for an adopted run."""
    evaluation: dict[str, Any]
    """The run's evaluation JSON (``sb3-wm evaluate``'s), returns and lengths per episode included."""


def _run_file(out: Path, seed: int) -> Path:
    return out / f"run-{seed}.json"


def _read_train_seconds(path: Path) -> float | None:
    """The training wall time a run's record holds so far; None where there is none, or it is unreadable
    (reported: the time of the earlier calls is then unknown, the run itself is not lost)."""
    if not path.is_file():
        return None
    try:
        seconds = json.loads(path.read_text())["train_seconds"]
        return None if seconds is None else float(seconds)
    except (OSError, ValueError, KeyError, TypeError):
        print(f"'{path}': unreadable run record, its training time so far is not counted", file=sys.stderr)
        return None


def _read_evaluation(path: Path) -> dict[str, Any] | None:
    """A run's evaluation JSON; None where there is none, or it is unreadable (reported: it is scored again)."""
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        if isinstance(data, dict) and isinstance(data.get("returns"), list):
            return data
    except (OSError, ValueError):
        pass
    print(f"'{path}': unreadable evaluation, scoring the run again", file=sys.stderr)
    return None


def run_one(config: StudyConfig, seed: int, adopted: str | None) -> dict[str, Any]:
    """
    Train (or adopt) one run and score it: resumable, and idempotent once done. A Ray task's body.

    :return: the run's :class:`RunRecord` as a dict
    """
    from sb3_worldmodel.agents.folder import read_agent_info
    from sb3_worldmodel.agents.train import train_agent
    from sb3_worldmodel.evaluate import evaluate_folder

    out = Path(config.out)
    record_path = _run_file(out, seed)
    agent_dir = resolve_path(adopted) if adopted else out / f"run-{seed}"
    train_seconds = _read_train_seconds(record_path)
    if adopted:
        check_adoptable(adopted, config.algo)
    elif read_status(agent_dir) != "done":
        start = time.perf_counter()
        try:
            train_agent(
                config.algo,
                agent_dir,
                world_model=config.world_model,
                pixels=config.pixels,
                config=config.recipe,
                seed=seed,
                device=config.device,
                progress_bar=config.progress_bar,
                **config.overrides,
            )
        finally:  # a run cut off and resumed counts the time of every call
            train_seconds = round((train_seconds or 0.0) + time.perf_counter() - start, 1)
            write_json(record_path, {"seed": seed, "train_seconds": train_seconds})
    eval_path = out / f"run-{seed}.{config.split}.json"
    evaluation = _read_evaluation(eval_path)
    model_sha256 = file_sha256(agent_dir / read_agent_info(agent_dir)["files"]["best"])
    wanted = get_split(config.split).seeds(config.episodes)
    same = evaluation is not None and (
        evaluation.get("seeds") == wanted
        and evaluation.get("model_sha256") == model_sha256
        and evaluation.get("max_episode_steps") == config.eval_max_episode_steps
    )
    if not same:
        evaluate_folder(
            agent_dir,
            episodes=config.episodes,
            split=config.split,
            workers=config.eval_workers,
            max_episode_steps=config.eval_max_episode_steps,
            out=eval_path,
            progress_bar=config.progress_bar,
        )
        evaluation = _read_evaluation(eval_path)
    where = adopted if adopted else os.path.relpath(agent_dir, out)
    return asdict(RunRecord(seed, where, adopted is not None, train_seconds, evaluation))


def read_status(agent_dir: Path) -> str | None:
    """The training status an agent folder records; None where there is no agent folder yet."""
    from sb3_worldmodel.agents.folder import AGENT_FILE, read_agent_info

    return read_agent_info(agent_dir).get("status") if (agent_dir / AGENT_FILE).is_file() else None


def check_adoptable(agent_dir: str, algo: str) -> int:
    """
    The run seed of an agent folder a study adopts.

    A run stopped before its end (status ``interrupted``) is adopted with its model-selection winner so far, and
    the result file records its status; a folder with no such model yet is refused.

    :raises UserError: not an agent folder, no model-selection winner yet, or an agent of another algorithm
    """
    from sb3_worldmodel.agents.folder import read_agent_info

    folder = resolve_path(agent_dir)
    info = read_agent_info(folder)
    best = info.get("files", {}).get("best")
    if info.get("status") != "done" and (best is None or not (folder / best).is_file()):
        raise UserError(
            f"adopted agent folder '{agent_dir}': training not finished (status {info.get('status')}) and no "
            "model-selection winner yet"
        )
    if info.get("algo") != algo:
        raise UserError(f"adopted agent folder '{agent_dir}': a {info.get('algo')} agent, not {algo}")
    return int(info.get("seed", 0))


def _no_state() -> None:
    return None


def _ray_task(_state: None, item: tuple[StudyConfig, int, str | None]) -> dict[str, Any]:
    config, seed, adopted = item
    return run_one(config, seed, adopted)


def run_study(config: StudyConfig, command: str | None = None) -> tuple[dict[str, Any], Path]:
    """
    ``sb3-wm study``: train and score every run (resuming what is there), then write the result file.

    :param command: the command line to record (None: this process's)
    :return: the result (as written) and the path of ``study.json``
    """
    out = check_output_dir(config.out, f"out '{config.out}'")
    out.mkdir(parents=True, exist_ok=True)
    if config.result is not None:
        check_output_file(config.result, f"result '{config.result}'")
    items: list[tuple[int, str | None]] = [(check_adoptable(path, config.algo), path) for path in config.adopt]
    taken = {seed for seed, _ in items}
    if len(taken) < len(items):
        raise UserError("adopted agent folders: two were trained with the same seed; a study's runs need their own")
    fresh = (seed for seed in range(config.first_seed, TRAINING.stop) if seed not in taken)
    items += [(next(fresh), None) for _ in range(config.runs - len(items))]
    if config.backend == "ray":
        from sb3_worldmodel.parallel.ray import RayWorkers

        task_config = StudyConfig(**{**asdict(config), "progress_bar": False})
        backend = BackendConfig("ray", config.ray_address, task_timeout=RUN_TASK_TIMEOUT)
        pool = RayWorkers(_no_state, _ray_task, min(len(items), config.runs), backend, max_workers=len(items))
        try:
            found = dict(
                pool.imap_unordered(
                    [(task_config, seed, adopt) for seed, adopt in items], [f"run seed {seed}" for seed, _ in items]
                )
            )
        finally:
            pool.close()
        records = [found[i] for i in range(len(items))]
    else:
        records = [run_one(config, seed, adopt) for seed, adopt in items]
    result = study_result(config, records, command)
    path = out / STUDY_FILE
    write_json(path, result)
    if config.result is not None:
        write_json(config.result, result)
    return result, path


def _commit() -> str | None:
    """The git commit of the package's checkout, with ``-dirty`` where its code (the package, train/, pyproject.toml)
    has uncommitted changes; None outside git."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--", "sb3_worldmodel", "train", "pyproject.toml"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("-dirty" if dirty else "")


def world_model_data_frames(world_model: str | os.PathLike) -> int | None:
    """
    Env frames of the data a world model was trained on (its own rollouts and those of earlier iterations), as
    ``pretrained/sources.json`` records for a shipped model or the checkpoint's provenance for another; None if
    neither says.
    """
    text = os.fspath(world_model)
    if text.startswith("pretrained:"):
        from sb3_worldmodel.files import pretrained_dir

        sources = pretrained_dir() / "sources.json"
        if sources.is_file():
            entry = json.loads(sources.read_text()).get(text.removeprefix("pretrained:"), {})
            if "data_frames" in entry:
                return int(entry["data_frames"])
    from sb3_worldmodel.models.world_model import WorldModel

    provenance = WorldModel.load(resolve_path(world_model)).provenance or {}
    frames = provenance.get("data_frames")
    return None if frames is None else int(frames)


def study_result(config: StudyConfig, records: list[dict[str, Any]], command: str | None = None) -> dict[str, Any]:
    """The result file's content: per-run records and their summary."""
    import torch

    from sb3_worldmodel.agents.folder import read_agent_info
    from sb3_worldmodel.models.device import cpu_fingerprint

    runs = []
    for record in records:
        evaluation = record["evaluation"]
        agent_dir = record["agent_dir"]
        info = read_agent_info(resolve_path(agent_dir) if record["adopted"] else Path(config.out) / agent_dir)
        progress = info.get("progress", {})
        runs.append(
            {
                "seed": record["seed"],
                "agent_dir": record["agent_dir"],
                "adopted": record["adopted"],
                "model_sha256": evaluation.get("model_sha256"),
                "status": info.get("status"),
                "agent_env_frames": info.get("env_frames"),
                "agent_train_frames": progress.get("train_frames"),
                "train_seconds": record["train_seconds"],
                "eval_seconds": evaluation.get("seconds"),
                "eval_cpu": evaluation.get("cpu"),
                "deterministic": evaluation.get("deterministic"),
                "mean": evaluation["mean"],
                "std": evaluation["std"],
                "min": evaluation["min"],
                "returns": evaluation["returns"],
                "lengths": evaluation["lengths"],
            }
        )
    seeds = records[0]["evaluation"]["seeds"]
    summary = summarize(
        [run["returns"] for run in runs], [seeds] * len(runs), run_names=[f"seed {run['seed']}" for run in runs]
    )
    wm = None
    if config.world_model is not None:
        wm_path = resolve_path(config.world_model)
        wm = {
            "name": os.fspath(config.world_model),
            "sha256": file_sha256(wm_path),
            "data_frames": world_model_data_frames(config.world_model),
        }
    return {
        "format": STUDY_FORMAT,
        "format_version": STUDY_FORMAT_VERSION,
        "name": config.title(),
        "recipe": config.recipe,
        "algo": config.algo,
        "obs": "pixels" if config.pixels else "world_model",
        "world_model": wm,
        "overrides": config.overrides,
        "table1_column": config.table1_column,
        "split": config.split,
        "episodes": config.episodes,
        "episode_seeds": [seeds[0], seeds[-1]],
        "eval_max_episode_steps": config.eval_max_episode_steps,
        "summary": summary.to_dict(),
        "runs": runs,
        "cpu": cpu_fingerprint(),
        "torch_threads": torch.get_num_threads(),
        "commit": _commit(),
        "version": __version__,
        "command": command if command is not None else shlex.join(["sb3-wm", *sys.argv[1:]]),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def read_study(path: str | os.PathLike) -> dict[str, Any]:
    """
    A study result file.

    :raises UserError: unreadable, or not a study result file of a known version
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"study result '{path}': unreadable ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != STUDY_FORMAT:
        raise UserError(f"study result '{path}': not a study result file (format {STUDY_FORMAT})")
    if data.get("format_version", 0) > STUDY_FORMAT_VERSION:
        raise UserError(
            f"study result '{path}': format version {data['format_version']} is newer than this package reads "
            f"({STUDY_FORMAT_VERSION}); upgrade sb3-worldmodel"
        )
    ScoreSummary.from_dict(data["summary"])  # a malformed summary fails here, not in a table
    return data
