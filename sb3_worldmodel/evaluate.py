"""
``sb3-wm evaluate``: an agent's returns over N fixed seeds (mean ± std, per-episode JSON) and videos.

Episodes run in this process, in worker processes or on Ray actors (:mod:`sb3_worldmodel.agents.episodes`), with
identical returns. Episodes are the first N seeds of a named split (:mod:`sb3_worldmodel.seeds`): ``validation`` by
default, ``test`` for reporting; every results file names its split.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_worldmodel.agents.folder import EVAL_SEED, Agent, load_agent, read_agent_info, resolve_world_model
from sb3_worldmodel.agents.registry import ALGORITHMS
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import (
    PRETRAINED_PREFIX,
    atomic_write,
    check_output_dir,
    check_output_file,
    file_sha256,
    pretrained_dir,
    resolve_path,
    write_json,
)
from sb3_worldmodel.parallel.backend import BackendConfig, default_workers
from sb3_worldmodel.play import VideoFile
from sb3_worldmodel.seeds import VALIDATION, get_split, split_of

# The episode runner and the device module (torch) are imported where episodes run, so that sb3-wm evaluate --help
# (which reads evaluate_folder's defaults) imports neither torch nor SB3.


@dataclass
class EvalResult:
    """Per-episode returns of one evaluation, in seed order."""

    seeds: list[int]
    """Episode seeds."""
    returns: list[float]
    """Episode returns (sum of rewards)."""
    lengths: list[int]
    """Episode lengths (steps)."""
    deterministic: bool = True
    """Whether the policy acted deterministically."""
    extra: dict[str, Any] = field(default_factory=dict)
    """What was evaluated (agent folder, model file, env, ...), written to the JSON."""

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))

    @property
    def min(self) -> float:
        return float(np.min(self.returns))

    @property
    def max(self) -> float:
        return float(np.max(self.returns))

    def summary(self) -> str:
        """``mean ± std (min, max, N episodes)``."""
        n = len(self.returns)
        episodes = f"{n} episode" if n == 1 else f"{n} episodes"
        return f"{self.mean:.1f} ± {self.std:.1f} (min {self.min:.1f}, max {self.max:.1f}, {episodes})"

    def to_dict(self) -> dict[str, Any]:
        return {
            **self.extra,
            "episodes": len(self.returns),
            "deterministic": self.deterministic,
            "mean": self.mean,
            "std": self.std,
            "min": self.min,
            "max": self.max,
            "seeds": list(self.seeds),
            "returns": list(self.returns),
            "lengths": list(self.lengths),
        }


def evaluate_agent(
    agent: Agent | str | os.PathLike,
    episodes: int = 100,
    seed: int = EVAL_SEED,
    seeds: Sequence[int] | None = None,
    workers: int | None = 0,
    deterministic: bool | None = None,
    which: str = "best",
    max_episode_steps: int | None = None,
    backend: BackendConfig | None = None,
    known: dict[int, tuple[float, int]] | None = None,
    on_episode: Callable[[int, float, int], None] | None = None,
) -> EvalResult:
    """
    Returns of an agent over fixed seeds. Serial and parallel runs give identical returns.

    :param agent: an agent folder (parallel or in-process) or an in-memory :class:`Agent` (in-process)
    :param episodes: number of episodes, on seeds ``seed`` .. ``seed + episodes - 1`` (unless ``seeds``)
    :param seed: first episode seed (1_000_000: the validation split, :mod:`sb3_worldmodel.seeds`)
    :param seeds: explicit episode seeds
    :param workers: worker processes (0: in-process; None: one per core)
    :param deterministic: act with the mean action (False: sample actions, seeded per episode; None: as the agent
        was trained to act, its config's ``deterministic``)
    :param which: model of an agent folder: "best" or "last"
    :param max_episode_steps: cut episodes after this many steps (None: CarRacing's 1000)
    :param backend: where the episodes run (None: local processes); with Ray, ``workers`` None is one actor
        per cluster CPU (at most one per episode)
    :param known: (return, length) of seeds already played (a resumed evaluation): not played again
    :param on_episode: called with (seed, return, length) the moment each episode ends
    """
    from sb3_worldmodel.agents.episodes import AgentSpec, evaluation_seeds, make_runner
    from sb3_worldmodel.models.device import cpu_fingerprint

    seeds = evaluation_seeds(episodes, seed) if seeds is None else [int(s) for s in seeds]
    if not seeds:
        raise UserError("no episodes to evaluate")
    backend = backend or BackendConfig()
    if backend.name == "process":
        workers = default_workers(len(seeds)) if workers is None else workers
    if not isinstance(agent, Agent):
        agent = load_agent(agent, which)  # in the parent too: clear errors and the world-model hash check
    deterministic = agent.acts_deterministically(deterministic)
    source: Agent | AgentSpec = agent
    if backend.name != "process" or workers > 0:
        if agent.agent_dir is None or agent.which not in ("best", "last"):
            raise ValueError("evaluate_agent: an in-memory agent evaluates in-process only; pass workers=0")
        source = AgentSpec(str(agent.agent_dir), agent.which, max_episode_steps=max_episode_steps)
    start = time.perf_counter()
    results = {seed: known[seed] for seed in seeds if known and seed in known}
    todo = [seed for seed in seeds if seed not in results]
    if todo:
        with make_runner(source, workers, max_episode_steps, backend, max_workers=len(todo)) as runner:
            for episode_seed, episode_return, length in runner.run_each(todo, deterministic):
                results[episode_seed] = (episode_return, length)
                if on_episode is not None:
                    on_episode(episode_seed, episode_return, length)
            workers = runner.workers
    returns = np.array([results[seed][0] for seed in seeds], dtype=np.float64)
    lengths = np.array([results[seed][1] for seed in seeds], dtype=np.int64)
    extra = {
        "agent_dir": None if agent.agent_dir is None else str(agent.agent_dir),
        "algo": agent.algo,
        "obs": agent.obs_mode,
        "which": agent.which,
        "env_id": agent.info.get("env_id"),
        "max_episode_steps": max_episode_steps,
        "workers": workers,
        "backend": backend.name,
        "seconds": round(time.perf_counter() - start, 3),
        "resumed_episodes": len(seeds) - len(todo),
        "cpu": cpu_fingerprint(),  # of this process: a Ray cluster's workers may differ
        "split": split_of(seeds),
    }
    return EvalResult(seeds, returns.tolist(), lengths.tolist(), deterministic, extra)


def record_videos(
    agent: Agent,
    seeds: Sequence[int],
    video_dir: str | os.PathLike,
    deterministic: bool = True,
    max_episode_steps: int | None = None,
) -> list[Path]:
    """
    Write one mp4 (OpenCV, mp4v) per seed, ``video_dir/episode-SEED.mp4``, from ``render_mode="rgb_array"``.

    :return: the video files
    """
    from sb3_worldmodel.agents.episodes import like_a_worker, run_episode

    video_dir = Path(video_dir)
    video_dir.mkdir(parents=True, exist_ok=True)
    env = agent.make_env(render_mode="rgb_array", max_episode_steps=max_episode_steps)
    fps = int(env.metadata.get("render_fps", 50))
    paths = []
    try:
        for seed in seeds:
            writer = VideoFile(video_dir / f"episode-{seed}.mp4", fps)
            try:
                with like_a_worker():
                    run_episode(agent, env, seed, deterministic, on_frame=writer.add)
            except BaseException:
                writer.discard()
                raise
            writer.close()
            paths.append(writer.path)
    finally:
        env.close()
    return paths


def evaluate_folder(
    agent_dir: str | os.PathLike,
    episodes: int = 100,
    split: str = VALIDATION.name,
    seed: int | None = None,
    workers: int | None = None,
    video_dir: str | os.PathLike | None = None,
    video_episodes: int = 1,
    deterministic: bool | None = None,
    out: str | os.PathLike | None = None,
    which: str = "best",
    max_episode_steps: int | None = None,
    backend: BackendConfig | None = None,
    progress_bar: bool = True,
) -> tuple[EvalResult, Path]:
    """
    ``sb3-wm evaluate``: evaluate an agent folder, write the per-episode returns to JSON (atomically) and
    optionally videos of the first episodes.

    :param split: play the first ``episodes`` seeds of this split (:data:`~sb3_worldmodel.seeds.EVALUATION_SPLITS`)
    :param seed: instead of ``split``, a first episode seed (episodes on ``seed`` .. ``seed + episodes - 1``)
    :param deterministic: act with the mean action; None: as the agent was trained to act (:func:`evaluate_agent`)
    :param out: JSON file (default ``agent_dir/eval.json``)
    :param video_dir: write mp4s of the first ``video_episodes`` episodes there
    :param backend: where the episodes run (None: local processes); videos are always recorded in this process
    :param progress_bar: show episodes done and the mean so far
    :return: the result and the JSON path
    """
    from sb3_worldmodel.agents.episodes import check_workers, evaluation_seeds

    seeds = get_split(split).seeds(episodes) if seed is None else evaluation_seeds(episodes, seed)
    if video_episodes < 0:
        raise UserError(f"video_episodes must be >= 0, got {video_episodes}")
    agent_dir = resolve_path(agent_dir)
    read_agent_info(agent_dir)  # the agent folder first: its errors name it
    out_path = Path(out) if out is not None else Path(agent_dir) / "eval.json"
    check_output_file(out_path, f"out '{out_path}'")
    if video_dir is not None and video_episodes:
        check_output_dir(video_dir, f"video_dir '{video_dir}'")
    agent = load_agent(agent_dir, which)
    deterministic = agent.acts_deterministically(deterministic)
    identity = {
        "agent_dir": str(Path(agent_dir).resolve()),
        "which": which,
        "model_sha256": file_sha256(Path(agent_dir) / ALGORITHMS[agent.algo].model_files[which]),
        "deterministic": deterministic,
        "max_episode_steps": max_episode_steps,
    }
    from tqdm.auto import tqdm

    check_workers(workers, backend)  # before the progress bar: a bad flag is one line, no bar above it
    progress = EvalProgress(progress_path(out_path), identity)
    known = progress.read()
    bar = tqdm(total=len(seeds), initial=len(known), desc="evaluate", unit="ep", disable=not progress_bar)
    returns = [r for r, _ in known.values()]

    def episode_done(episode_seed: int, episode_return: float, length: int) -> None:
        progress.add(episode_seed, episode_return, length)
        returns.append(episode_return)
        bar.update(1)
        bar.set_postfix(mean=f"{np.mean(returns):.1f}", last=f"{episode_return:.1f}")

    try:
        result = evaluate_agent(
            agent,
            seeds=seeds,
            workers=workers,
            deterministic=deterministic,
            max_episode_steps=max_episode_steps,
            backend=backend,
            known=known,
            on_episode=episode_done,
        )
    finally:
        bar.close()
        progress.close()

    # Paths relative to the JSON's folder, so that a results file still names the right files once its folder
    # moves (a shipped pretrained agent, a copied run).
    def near_out(path: str | os.PathLike) -> str:
        return os.path.relpath(Path(path).resolve(), out_path.parent.resolve())

    result.extra["agent_dir"] = near_out(agent_dir)
    result.extra["model_sha256"] = identity["model_sha256"]
    if agent.world_model is not None:
        wm_path = resolve_world_model(agent.info, Path(agent_dir), check_hash=False)
        result.extra["world_model"] = {"path": near_out(wm_path), "sha256": file_sha256(wm_path)}
    if video_dir is not None and video_episodes:
        videos = record_videos(agent, seeds[:video_episodes], video_dir, deterministic, max_episode_steps)
        result.extra["videos"] = [near_out(p) for p in videos]
    write_json(out_path, result.to_dict())
    progress.path.unlink(missing_ok=True)
    return result, out_path


def compare_with_record(agent_dir: str | os.PathLike, result: EvalResult) -> str | None:
    """
    For ``pretrained:NAME``: a line setting ``result`` beside the score ``pretrained/manifest.json`` records for
    it, and whether it is the same (the same episodes on the same kind of CPU must give the same returns; on
    another kind, or one the record does not name, they drift apart, see pretrained/README.md). None for any other
    folder, or a shipped model the manifest does not score.
    """
    text = os.fspath(agent_dir)
    manifest = pretrained_dir() / "manifest.json"
    if not text.startswith(PRETRAINED_PREFIX) or not manifest.is_file():
        return None
    try:  # after the evaluation, whose results are written: a bad record is reported, not raised
        score = json.loads(manifest.read_text()).get(text[len(PRETRAINED_PREFIX) :], {}).get("score")
        if not score:
            return None
        cpu = score.get("cpu")
        where = f"on {cpu['model']} ({cpu['capability']})" if cpu else "on a CPU it does not name"
        line = (
            f"recorded in {manifest}: {score['mean']:.1f} ± {score['std']:.1f} over {score['episodes']} episodes "
            f"from seed {score['seed']} {where}: "
        )
        recorded = (score["episodes"], score["seed"], score["deterministic"], score.get("max_episode_steps"))
    except (OSError, ValueError, AttributeError, KeyError, TypeError) as exc:
        return f"'{manifest}': no readable score to compare with ({type(exc).__name__}: {exc})"
    episodes = (len(result.seeds), result.seeds[0], result.deterministic, result.extra.get("max_episode_steps"))
    if episodes != recorded:
        return line + "other episodes than these, not comparable"
    if abs(result.mean - score["mean"]) <= 1e-6 and abs(result.std - score["std"]) <= 1e-6:
        return line + "the same"
    from sb3_worldmodel.models.device import cpu_fingerprint

    here = cpu_fingerprint()
    if cpu == here:
        return line + f"differs by {result.mean - score['mean']:+.1f} on the same kind of CPU"
    return line + (
        f"differs by {result.mean - score['mean']:+.1f}; this is {here['model']} ({here['capability']}), "
        "and on another kind of CPU the episodes drift apart"
    )


def progress_path(out: Path) -> Path:
    """The per-episode progress file of an evaluation writing ``out``: ``eval.json`` -> ``eval.progress.jsonl``."""
    stem = out.name[: -len(out.suffix)] if out.suffix else out.name
    return out.with_name(f"{stem}.progress.jsonl")


class EvalProgress:
    """
    Every finished episode of an evaluation, one JSON line each, appended the moment it ends: a killed
    ``sb3-wm evaluate`` rerun with the same settings plays only the episodes that are missing.

    The first line records what is evaluated (agent folder, model file's sha256, deterministic, episode cut);
    a file from another evaluation is started afresh. Lines cut short by a kill are ignored.
    """

    def __init__(self, path: Path, identity: dict[str, Any]) -> None:
        self.path, self.identity = path, identity
        self._file = None

    def read(self) -> dict[int, tuple[float, int]]:
        known: dict[int, tuple[float, int]] = {}
        lines = self.path.read_text().splitlines() if self.path.is_file() else []
        try:
            header = json.loads(lines[0]) if lines else None
        except ValueError:
            header = None
        if header == {"evaluation": self.identity}:
            for line in lines[1:]:
                try:
                    entry = json.loads(line)
                    known[int(entry["seed"])] = (float(entry["return"]), int(entry["length"]))
                except (ValueError, KeyError, TypeError):
                    continue
        entries = [{"evaluation": self.identity}]
        entries += [{"seed": seed, "return": r, "length": n} for seed, (r, n) in sorted(known.items())]
        text = "".join(json.dumps(entry) + "\n" for entry in entries)  # the complete lines only, atomically
        atomic_write(self.path, lambda tmp: Path(tmp).write_text(text))
        self._file = open(self.path, "a")  # noqa: SIM115  (kept open for the appends, closed by close())
        return known

    def add(self, seed: int, episode_return: float, length: int) -> None:
        self._write({"seed": seed, "return": episode_return, "length": length})

    def _write(self, entry: dict[str, Any]) -> None:
        self._file.write(json.dumps(entry) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
