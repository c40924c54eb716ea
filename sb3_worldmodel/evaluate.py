"""
N-episode evaluation of trained agents on fixed seeds, in-process or in worker processes, and videos.

Every episode is a function of (policy, seed) alone, so the in-process and parallel runs give identical
returns: each worker builds its env once and reuses it (``reset(seed=...)`` rebuilds the track), runs torch
single-threaded, and seeds torch with the episode seed for stochastic policies. The same
:class:`EpisodeRunner` scores CMA-ES candidates and every model-selection check in training.

Seed ranges (disjoint; see :mod:`sb3_worldmodel.agents`): evaluation uses S .. S+N-1 with S = 1_000_000 by
default, model selection 900_000 .. 900_000 + eval_episodes - 1, training 2_000_000 and up, collection below.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import gymnasium as gym
import numpy as np
import torch

from sb3_worldmodel.agents import EVAL_SEED, Agent, file_sha256, load_agent, make_raw_env, write_json
from sb3_worldmodel.errors import UserError

if TYPE_CHECKING:
    from sb3_worldmodel.ray_backend import RayEpisodeRunner

BACKENDS = ("process", "ray")
DEFAULT_TASK_TIMEOUT = 600.0  # seconds; a full 1000-step episode or rollout takes a few seconds on one core


@dataclass(frozen=True)
class BackendConfig:
    """
    Where worker tasks (CMA-ES candidate episodes, evaluation episodes, rollouts) run: local worker processes, or
    Ray actors on this machine or a cluster (:mod:`sb3_worldmodel.ray_backend`, ``pip install -e ".[ray]"``).
    Results are the same on both: every task is a function of its seed.
    """

    name: str = "process"
    """``"process"`` (multiprocessing, the default) or ``"ray"``."""
    ray_address: str | None = None
    """Ray: cluster to join (``"auto"``, ``"HOST:6379"``, ``"ray://HOST:10001"``); None: ``RAY_ADDRESS`` if set,
    else a local Ray instance on this machine."""
    task_timeout: float | None = None
    """Ray: seconds a task may run before it is counted as failed and retried (None: ``DEFAULT_TASK_TIMEOUT``)."""
    max_attempts: int = 3
    """Ray: a task whose worker dies or that times out this many times stops the run, with an error naming it."""
    start_timeout: float = 300.0
    """Ray: seconds to wait for a first worker to start (env built, world model or agent loaded) before giving up."""

    def __post_init__(self) -> None:
        if self.name not in BACKENDS:
            raise UserError(f"--backend: unknown backend {self.name!r}; choose one of {', '.join(BACKENDS)}")
        if self.name != "ray":
            for flag, value in (("--ray-address", self.ray_address), ("--task-timeout", self.task_timeout)):
                if value is not None:
                    raise UserError(f"{flag} is for --backend ray, not --backend {self.name}")
        if self.task_timeout is not None and not (0 < self.task_timeout < float("inf")):
            raise UserError(f"--task-timeout: must be a positive number of seconds, got {self.task_timeout}")
        if not (0 < self.start_timeout < float("inf")):
            raise UserError(f"start_timeout must be a positive number of seconds, got {self.start_timeout}")
        if self.max_attempts < 1:
            raise UserError(f"max_attempts must be >= 1, got {self.max_attempts}")

    @property
    def timeout(self) -> float:
        """The task timeout in seconds."""
        return DEFAULT_TASK_TIMEOUT if self.task_timeout is None else float(self.task_timeout)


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
        return (
            f"{self.mean:.1f} ± {self.std:.1f} (min {self.min:.1f}, max {self.max:.1f}, {len(self.returns)} episodes)"
        )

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


def run_episode(
    policy: Any,
    env: gym.Env,
    seed: int,
    deterministic: bool = True,
    on_frame: Callable[[np.ndarray], None] | None = None,
) -> tuple[float, int]:
    """
    One episode from ``env.reset(seed=seed)`` until it terminates or is truncated.

    :param policy: anything with SB3's ``predict(obs, state, episode_start, deterministic) -> (action, state)``
    :param env: the wrapped env the policy reads
    :param seed: episode seed (also seeds torch, for stochastic policies)
    :param on_frame: called with ``env.render()`` after the reset and after every step (videos)
    :return: (return, length)
    """
    observation, _ = env.reset(seed=seed)
    torch.manual_seed(seed)
    if on_frame is not None:
        on_frame(env.render())
    state, episode_start = None, np.ones((1,), dtype=bool)
    total, length = 0.0, 0
    while True:
        action, state = policy.predict(
            observation, state=state, episode_start=episode_start, deterministic=deterministic
        )
        observation, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        length += 1
        episode_start = np.zeros((1,), dtype=bool)
        if on_frame is not None:
            on_frame(env.render())
        if terminated or truncated:
            return total, length


@dataclass(frozen=True)
class AgentSpec:
    """
    What a worker process builds once: an agent from its folder, or (``world_model`` set) a bare world-model env
    for linear controllers whose parameters come with each task (CMA-ES candidates).
    """

    agent_dir: str | None = None
    """Agent folder to load."""
    which: str = "best"
    """Model file of the folder: "best" or "last"."""
    world_model: str | None = None
    """World-model checkpoint of controller tasks (instead of ``agent_dir``)."""
    fast_env: bool = True
    """Fast CarRacing (controller tasks; agents use their own record)."""
    max_episode_steps: int | None = None
    """Cut episodes after this many steps (None: CarRacing's 1000)."""

    def build(self) -> tuple[Agent | None, gym.Env]:
        if self.world_model is not None:
            from sb3_worldmodel.wrappers import WorldModelObsWrapper

            return None, WorldModelObsWrapper(
                make_raw_env(self.fast_env, None, self.max_episode_steps), self.world_model
            )
        agent = load_agent(self.agent_dir, self.which, device="cpu", check_hash=False)
        return agent, agent.make_env(max_episode_steps=self.max_episode_steps)


def _episode(agent: Agent | None, env: gym.Env, task: tuple[int, bool, np.ndarray | None]) -> tuple[float, int]:
    seed, deterministic, params = task
    if params is not None:
        from sb3_worldmodel.controller import LinearController

        policy = LinearController.from_params(params, env.observation_space.shape[0], env.action_space.shape[0])
    else:
        policy = agent
    return run_episode(policy, env, seed, deterministic)


EpisodeTask = tuple[int, bool, "np.ndarray | None"]
"""(seed, deterministic, linear-controller parameters or None): one episode, the unit of work of every runner."""


def episode_tasks(
    seeds: Sequence[int], deterministic: bool = True, params: Sequence[np.ndarray] | None = None
) -> tuple[list[EpisodeTask], tuple[int, ...]]:
    """
    The episodes of :meth:`EpisodeRunner.run`: every parameter vector (or the agent) on every seed.

    :return: the tasks, candidate-major, and the shape of the result arrays
    """
    plist = [None] if params is None else [np.asarray(p, dtype=np.float64) for p in params]
    tasks = [(int(seed), deterministic, p) for p in plist for seed in seeds]
    shape = (len(seeds),) if params is None else (len(plist), len(seeds))
    return tasks, shape


def stack_results(results: Sequence[tuple[float, int]], shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(returns, lengths) arrays of ``shape`` from per-task (return, length) pairs in task order."""
    returns = np.array([r for r, _ in results], dtype=np.float64)
    lengths = np.array([n for _, n in results], dtype=np.int64)
    return returns.reshape(shape), lengths.reshape(shape)


class Runner(Protocol):
    """What CMA-ES, model selection and evaluation need of a runner: :class:`EpisodeRunner` or its Ray twin."""

    workers: int

    def run(
        self, seeds: Sequence[int], deterministic: bool = True, params: Sequence[np.ndarray] | None = None
    ) -> tuple[np.ndarray, np.ndarray]: ...

    def close(self) -> None: ...

    def __enter__(self) -> Runner: ...

    def __exit__(self, *exc_info) -> None: ...


_worker_state: dict[str, Any] = {}  # one per worker process: what the pool initializer built


def _init_worker(spec: AgentSpec) -> None:
    torch.set_num_threads(1)
    _worker_state["agent"], _worker_state["env"] = spec.build()


def _worker_episode(task: tuple[int, bool, np.ndarray | None]) -> tuple[float, int]:
    return _episode(_worker_state["agent"], _worker_state["env"], task)


@contextlib.contextmanager
def _like_a_worker() -> Iterator[None]:
    """In-process episodes compute like a worker's (one torch thread) and leave the caller's RNG untouched."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.random.fork_rng(devices=range(torch.cuda.device_count()) if torch.cuda.is_initialized() else []):
            yield
    finally:
        torch.set_num_threads(threads)


class EpisodeRunner:
    """
    Runs episodes on given seeds: in this process (``workers=0``) or in a long-lived pool of ``workers``
    processes that each build the env and load the agent once (never once per episode).

    :param agent: an in-memory :class:`Agent` (in-process only), or an :class:`AgentSpec`
    :param workers: worker processes (0: in-process)
    :param max_episode_steps: cut episodes after this many steps (in-memory agents; specs carry their own)
    """

    def __init__(self, agent: Agent | AgentSpec, workers: int = 0, max_episode_steps: int | None = None) -> None:
        if workers < 0:
            raise UserError(f"workers must be >= 0, got {workers}")
        self.workers = workers
        self._pool = None
        self._agent: Agent | None = None
        self._env: gym.Env | None = None
        if isinstance(agent, Agent):
            if workers > 0:
                raise ValueError("EpisodeRunner: an in-memory Agent runs in-process; pass workers=0 or an AgentSpec")
            self._agent, self._env = agent, agent.make_env(max_episode_steps=max_episode_steps)
        elif workers > 0:
            # spawn: workers import torch afresh instead of inheriting the parent's threads (fork-safety).
            # An executor rather than multiprocessing.Pool: a worker that dies fails the run (BrokenProcessPool)
            # instead of being restarted forever.
            self._pool = ProcessPoolExecutor(
                workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker, initargs=(agent,)
            )
        else:
            self._agent, self._env = agent.build()

    def run(
        self, seeds: Sequence[int], deterministic: bool = True, params: Sequence[np.ndarray] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        :param seeds: episode seeds
        :param params: linear-controller parameter vectors: every one plays every seed (AgentSpec with a world model)
        :return: returns and lengths, shape (len(seeds),), or (len(params), len(seeds)) with ``params``
        """
        tasks, shape = episode_tasks(seeds, deterministic, params)
        if self._pool is not None:
            try:
                results = list(self._pool.map(_worker_episode, tasks))
            except BrokenProcessPool as exc:
                raise RuntimeError(
                    "an evaluation worker process died (see its error above); rerun with workers=0 to debug"
                ) from exc
        else:
            with _like_a_worker():
                results = [_episode(self._agent, self._env, task) for task in tasks]
        return stack_results(results, shape)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._env is not None:
            self._env.close()
            self._env = None

    def __enter__(self) -> EpisodeRunner:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def make_runner(
    agent: Agent | AgentSpec,
    workers: int | None = 0,
    max_episode_steps: int | None = None,
    backend: BackendConfig | None = None,
    max_workers: int | None = None,
) -> EpisodeRunner | RayEpisodeRunner:
    """
    An episode runner on the chosen backend; both have the same ``run``/``close`` and give the same results.

    :param agent: an :class:`AgentSpec` (an in-memory :class:`Agent` runs in-process only)
    :param workers: process: worker processes (0: in-process; None: one per core); ray: actors (None: one per
        cluster CPU; 0 is refused)
    :param max_episode_steps: cut episodes after this many steps (in-memory agents; specs carry their own)
    :param backend: where the episodes run (None: local processes)
    :param max_workers: at most this many workers when ``workers`` is None (the tasks of one ``run`` call)
    """
    backend = backend or BackendConfig()
    if backend.name == "process":
        if workers is None:
            workers = default_workers(max_workers or os.cpu_count() or 1)
        return EpisodeRunner(agent, workers, max_episode_steps)
    if workers is not None and workers < 1:
        raise UserError(f"--workers {workers} runs in-process; with --backend ray give --workers >= 1 or leave it out")
    if not isinstance(agent, AgentSpec):
        raise ValueError("make_runner: Ray workers load the agent from its folder; pass an AgentSpec")
    from sb3_worldmodel.ray_backend import RayEpisodeRunner  # raises UserError when Ray is not installed

    return RayEpisodeRunner(agent, workers, backend, max_workers)


def evaluation_seeds(episodes: int, seed: int = EVAL_SEED) -> list[int]:
    """The fixed, distinct seeds seed .. seed + episodes - 1."""
    if episodes <= 0:
        raise UserError(f"--episodes must be a positive number of episodes, got {episodes}")
    if seed < 0:
        raise UserError(f"--seed must be >= 0, got {seed}")
    return list(range(seed, seed + episodes))


def default_workers(episodes: int) -> int:
    """One worker per CPU core, at most one per episode."""
    return max(1, min(os.cpu_count() or 1, episodes))


def evaluate_agent(
    agent: Agent | str | os.PathLike,
    episodes: int = 100,
    seed: int = EVAL_SEED,
    seeds: Sequence[int] | None = None,
    workers: int | None = 0,
    deterministic: bool = True,
    which: str = "best",
    max_episode_steps: int | None = None,
    backend: BackendConfig | None = None,
) -> EvalResult:
    """
    Returns of an agent over fixed seeds. Serial and parallel runs give identical returns.

    :param agent: an agent folder (parallel or in-process) or an in-memory :class:`Agent` (in-process)
    :param episodes: number of episodes, on seeds ``seed`` .. ``seed + episodes - 1`` (unless ``seeds``)
    :param seed: first episode seed (1_000_000: disjoint from training, selection and collection seeds)
    :param seeds: explicit episode seeds
    :param workers: worker processes (0: in-process; None: one per core)
    :param deterministic: act deterministically (False: sample actions; seeded per episode)
    :param which: model of an agent folder: "best" or "last"
    :param max_episode_steps: cut episodes after this many steps (None: CarRacing's 1000)
    :param backend: where the episodes run (None: local processes); with Ray, ``workers`` None is one actor
        per cluster CPU (at most one per episode)
    """
    seeds = evaluation_seeds(episodes, seed) if seeds is None else [int(s) for s in seeds]
    if not seeds:
        raise UserError("no episodes to evaluate")
    backend = backend or BackendConfig()
    if backend.name == "process":
        workers = default_workers(len(seeds)) if workers is None else workers
    if not isinstance(agent, Agent):
        agent = load_agent(agent, which)  # in the parent too: clear errors and the world-model hash check
    source: Agent | AgentSpec = agent
    if backend.name != "process" or workers > 0:
        if agent.agent_dir is None or agent.which not in ("best", "last"):
            raise ValueError("evaluate_agent: an in-memory agent evaluates in-process only; pass workers=0")
        source = AgentSpec(str(agent.agent_dir), agent.which, max_episode_steps=max_episode_steps)
    start = time.perf_counter()
    with make_runner(source, workers, max_episode_steps, backend, max_workers=len(seeds)) as runner:
        returns, lengths = runner.run(seeds, deterministic)
        workers = runner.workers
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
    import cv2

    video_dir = Path(video_dir)
    video_dir.mkdir(parents=True, exist_ok=True)
    env = agent.make_env(render_mode="rgb_array", max_episode_steps=max_episode_steps)
    fps = int(env.metadata.get("render_fps", 50))
    paths = []
    try:
        for seed in seeds:
            path = video_dir / f"episode-{seed}.mp4"
            partial = video_dir / f".episode-{seed}.partial.mp4"  # cv2 picks the container from the suffix
            writer: list[cv2.VideoWriter] = []

            def on_frame(frame: np.ndarray, writer=writer, partial=partial) -> None:
                if not writer:
                    height, width = frame.shape[:2]
                    writer.append(cv2.VideoWriter(str(partial), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height)))
                    if not writer[0].isOpened():
                        raise UserError(f"--video '{video_dir}': OpenCV cannot write mp4 files there")
                writer[0].write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))

            with _like_a_worker():
                run_episode(agent, env, seed, deterministic, on_frame=on_frame)
            writer[0].release()
            os.replace(partial, path)
            paths.append(path)
    finally:
        env.close()
    return paths


def evaluate_folder(
    agent_dir: str | os.PathLike,
    episodes: int = 100,
    seed: int = EVAL_SEED,
    workers: int | None = None,
    video_dir: str | os.PathLike | None = None,
    video_episodes: int = 1,
    deterministic: bool = True,
    out: str | os.PathLike | None = None,
    which: str = "best",
    max_episode_steps: int | None = None,
    backend: BackendConfig | None = None,
) -> tuple[EvalResult, Path]:
    """
    ``sb3-wm evaluate``: evaluate an agent folder, write the per-episode returns to JSON (atomically) and
    optionally videos of the first episodes.

    :param out: JSON file (default ``agent_dir/eval.json``)
    :param video_dir: write mp4s of the first ``video_episodes`` episodes there
    :param backend: where the episodes run (None: local processes); videos are always recorded in this process
    :return: the result and the JSON path
    """
    seeds = evaluation_seeds(episodes, seed)
    if video_episodes < 0:
        raise UserError(f"--video-episodes must be >= 0, got {video_episodes}")
    agent = load_agent(agent_dir, which)
    result = evaluate_agent(
        agent,
        seeds=seeds,
        workers=workers,
        deterministic=deterministic,
        max_episode_steps=max_episode_steps,
        backend=backend,
    )
    if agent.world_model is not None:
        from sb3_worldmodel.agents import resolve_world_model

        wm_path = resolve_world_model(agent.info, Path(agent_dir), check_hash=False)
        result.extra["world_model"] = {"path": str(wm_path), "sha256": file_sha256(wm_path)}
    if video_dir is not None and video_episodes:
        videos = record_videos(agent, seeds[:video_episodes], video_dir, deterministic, max_episode_steps)
        result.extra["videos"] = [str(p) for p in videos]
    out_path = Path(out) if out is not None else Path(agent_dir) / "eval.json"
    write_json(out_path, result.to_dict())
    return result, out_path
