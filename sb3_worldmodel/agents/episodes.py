"""
Episodes on fixed seeds, the unit of work of CMA-ES candidates, model selection and evaluation: in this process,
in a long-lived pool of worker processes, or on Ray actors (``backend``), with identical returns.

Every episode is a function of (policy, seed) alone: each worker builds its env once and reuses it
(``reset(seed=...)`` rebuilds the track), runs torch single-threaded, and seeds torch with the episode seed for
stochastic policies.

Seed ranges (disjoint; see :mod:`sb3_worldmodel.agents.folder`): evaluation uses S .. S+N-1 with S = 1_000_000 by
default, model selection 900_000 .. 900_000 + eval_episodes - 1, training 2_000_000 and up, collection below.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import gymnasium as gym
import numpy as np
import torch

from sb3_worldmodel.agents.controller import LinearController
from sb3_worldmodel.agents.folder import EVAL_SEED, Agent, load_agent
from sb3_worldmodel.agents.lockstep import LockstepEpisodes, batch_slices
from sb3_worldmodel.envs.factory import make_raw_env
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.parallel.backend import (
    BackendConfig,
    available_cpus,
    default_workers,
    shutdown_pool,
    worker_context,
)
from sb3_worldmodel.parallel.lifetime import die_with_parent_if_worker
from sb3_worldmodel.wrappers import WorldModelObsWrapper, load_world_model


class Step(NamedTuple):
    """One step of an episode, as :func:`run_episode` reports it to ``on_step``."""

    observation: np.ndarray
    """What the policy read."""
    action: np.ndarray
    """What it did."""
    next_observation: np.ndarray
    """What the env returned."""
    episode_return: float
    """The return so far, this step's reward included."""
    length: int
    """Env frames so far, this step's included."""


def run_episode(
    policy: Any,
    env: gym.Env,
    seed: int,
    deterministic: bool = True,
    on_frame: Callable[[np.ndarray], None] | None = None,
    on_step: Callable[[Step], None] | None = None,
) -> tuple[float, int]:
    """
    One episode from ``env.reset(seed=seed)`` until it terminates or is truncated.

    :param policy: anything with SB3's ``predict(obs, state, episode_start, deterministic) -> (action, state)``
    :param env: the wrapped env the policy reads
    :param seed: episode seed (also seeds torch, for stochastic policies)
    :param on_frame: called with ``env.render()`` after the reset and after every step (videos)
    :param on_step: called after every step with its :class:`Step` (``sb3-wm play``)
    :return: (return, length in env frames)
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
        next_observation, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        length += info.get("frames", 1)  # env frames: an action repeat takes several per step
        episode_start = np.zeros((1,), dtype=bool)
        if on_frame is not None:
            on_frame(env.render())
        if on_step is not None:
            on_step(Step(observation, action, next_observation, total, length))
        observation = next_observation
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
    candidate: int | None = None
    """Instead of ``which``, the folder's final-selection candidate checked at this many timesteps."""
    world_model: str | None = None
    """World-model checkpoint of controller tasks (instead of ``agent_dir``)."""
    fast_env: bool = True
    """Fast CarRacing (controller tasks; agents use their own record)."""
    max_episode_steps: int | None = None
    """Cut episodes after this many steps (None: CarRacing's 1000)."""

    squash: str = "clip_brake"
    """How controller tasks' outputs become actions (:data:`~sb3_worldmodel.agents.controller.SQUASHES`)."""
    no_progress_patience: int | None = None
    """Controller tasks: end episodes after this many steps without a new tile (training only)."""
    skipped_tile_penalty: float = 0.0
    """Controller tasks: charged per tile left unvisited behind the car when an episode ends (training only)."""
    batch_episodes: int = 1
    """Controller tasks: play up to this many episodes in lock-step with one batched world-model call per step
    (:mod:`~sb3_worldmodel.agents.lockstep`); results depend on it, never on the number of workers."""

    def build(self) -> tuple[Agent | Callable[[np.ndarray], LinearController], gym.Env | LockstepEpisodes]:
        """
        The env, and the agent; for controller tasks, what makes a controller from a task's parameters, and the
        wrapped env (``batch_episodes`` 1) or the lock-step player.
        """
        if self.world_model is not None:
            make_env = functools.partial(
                make_raw_env,
                self.fast_env,
                None,
                self.max_episode_steps,
                self.no_progress_patience,
                skipped_tile_penalty=self.skipped_tile_penalty,
            )
            world_model = load_world_model(self.world_model)
            sizes = {"obs_size": world_model.config.obs_size, "action_dim": world_model.config.action_dim}
            controller = functools.partial(LinearController.from_params, **sizes, squash=self.squash)
            if self.batch_episodes > 1:
                return controller, LockstepEpisodes(world_model, make_env)
            return controller, WorldModelObsWrapper(make_env(), world_model)
        agent = load_agent(self.agent_dir, self.which, device="cpu", check_hash=False, candidate=self.candidate)
        return agent, agent.make_env(max_episode_steps=self.max_episode_steps)


def _episode(
    agent: Agent | Callable[[np.ndarray], LinearController], env: gym.Env, task: EpisodeTask
) -> tuple[float, int]:
    seed, deterministic, params = task
    policy = agent if params is None else agent(params)
    return run_episode(policy, env, seed, deterministic)


def _play(state: tuple[Any, gym.Env | LockstepEpisodes], batch: Sequence[EpisodeTask]) -> list[tuple[float, int]]:
    """The episodes of one batch: in lock-step where the state has a lock-step player, else one by one."""
    agent, env = state
    if isinstance(env, LockstepEpisodes):
        return env.play([agent(params) for _, _, params in batch], [seed for seed, _, _ in batch])
    return [_episode(agent, env, task) for task in batch]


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


def task_batches(count: int, spec: Agent | AgentSpec) -> list[slice]:
    """
    The batches of ``count`` tasks: controller tasks in groups of at most ``spec.batch_episodes`` (a function of
    the task count alone, so of no worker count), agent episodes one by one.
    """
    size = spec.batch_episodes if isinstance(spec, AgentSpec) and spec.world_model is not None else 1
    return batch_slices(count, size)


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

    def run_each(self, seeds: Sequence[int], deterministic: bool = True) -> Iterator[tuple[int, float, int]]: ...

    def close(self) -> None: ...

    def __enter__(self) -> Runner: ...

    def __exit__(self, *exc_info) -> None: ...


_worker_state: dict[str, Any] = {}  # one per worker process: what the pool initializer built


def _init_worker(spec: AgentSpec) -> None:
    die_with_parent_if_worker()  # never outlive the run that started this worker, however it ends
    torch.set_num_threads(1)
    _worker_state["agent"], _worker_state["env"] = spec.build()


def _worker_episode(task: tuple[int, bool, np.ndarray | None]) -> tuple[float, int]:
    return _episode(_worker_state["agent"], _worker_state["env"], task)


def _worker_batch(batch: list[EpisodeTask]) -> list[tuple[float, int]]:
    return _play((_worker_state["agent"], _worker_state["env"]), batch)


@contextlib.contextmanager
def like_a_worker() -> Iterator[None]:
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
        check_workers(workers, None)
        self.workers = workers
        self._spec = agent
        self._pool = None
        self._agent: Agent | None = None
        self._env: gym.Env | LockstepEpisodes | None = None
        if isinstance(agent, Agent):
            if workers > 0:
                raise ValueError("EpisodeRunner: an in-memory Agent runs in-process; pass workers=0 or an AgentSpec")
            self._agent, self._env = agent, agent.make_env(max_episode_steps=max_episode_steps)
        elif workers > 0:
            # An executor rather than multiprocessing.Pool: a worker that dies fails the run (BrokenProcessPool)
            # instead of being restarted forever.
            self._pool = ProcessPoolExecutor(
                workers, mp_context=worker_context(), initializer=_init_worker, initargs=(agent,)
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
        batches = [tasks[part] for part in task_batches(len(tasks), self._spec)]
        if self._pool is not None:
            try:
                done = list(self._pool.map(_worker_batch, batches))
            except BrokenProcessPool as exc:
                raise RuntimeError(
                    "an evaluation worker process died (see its error above); rerun with workers=0 to debug"
                ) from exc
        else:
            with like_a_worker():
                done = [_play((self._agent, self._env), batch) for batch in batches]
        return stack_results([result for batch in done for result in batch], shape)

    def run_each(self, seeds: Sequence[int], deterministic: bool = True) -> Iterator[tuple[int, float, int]]:
        """The agent on every seed, one (seed, return, length) as each episode ends (in no fixed order)."""
        tasks, _ = episode_tasks(seeds, deterministic)
        if self._pool is None:
            for task in tasks:
                with like_a_worker():
                    result = _episode(self._agent, self._env, task)
                yield task[0], result[0], result[1]
            return
        from concurrent.futures import as_completed

        futures = {self._pool.submit(_worker_episode, task): task[0] for task in tasks}
        try:
            for future in as_completed(futures):
                try:
                    episode_return, length = future.result()
                except BrokenProcessPool as exc:
                    raise RuntimeError(
                        "an evaluation worker process died (see its error above); rerun with workers=0 to debug"
                    ) from exc
                yield futures[future], episode_return, length
        finally:
            for future in futures:
                future.cancel()

    def close(self, kill_workers: bool = False) -> None:
        """:param kill_workers: end the workers without waiting for the episodes they are playing"""
        if self._pool is not None:
            shutdown_pool(self._pool, kill_workers)
            self._pool = None
        if self._env is not None:
            self._env.close()
            self._env = None

    def __enter__(self) -> EpisodeRunner:
        return self

    def __exit__(self, exc_type, *exc_info) -> None:
        self.close(kill_workers=exc_type is not None)


def check_workers(workers: int | None, backend: BackendConfig | None) -> None:
    """
    :raises UserError: a worker count the backend cannot run (negative; 0, which means in-process, on Ray)
    """
    if workers is not None and workers < 0:
        raise UserError(f"workers must be >= 0, got {workers}")
    if backend is not None and backend.name != "process" and workers == 0:
        raise UserError(f"workers {workers} runs in-process; with backend {backend.name} give workers >= 1 or None")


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
            workers = default_workers(max_workers or available_cpus())
        return EpisodeRunner(agent, workers, max_episode_steps)
    check_workers(workers, backend)
    if not isinstance(agent, AgentSpec):
        raise ValueError("make_runner: Ray workers load the agent from its folder; pass an AgentSpec")
    return RayEpisodeRunner(agent, workers, backend, max_workers)


def evaluation_seeds(episodes: int, seed: int = EVAL_SEED) -> list[int]:
    """The fixed, distinct seeds seed .. seed + episodes - 1."""
    if episodes <= 0:
        raise UserError(f"episodes must be a positive number of episodes, got {episodes}")
    if seed < 0:
        raise UserError(f"seed must be >= 0, got {seed}")
    return list(range(seed, seed + episodes))


def _batch_name(part: slice, tasks: list[EpisodeTask], trials: int, candidates: bool) -> str:
    def one(i: int) -> str:
        seed = tasks[i][0]
        return f"candidate {i // trials} on episode seed {seed}" if candidates else f"episode seed {seed}"

    last = part.stop - 1
    return one(part.start) if last == part.start else f"{one(part.start)} .. {one(last)}"


class RayEpisodeRunner:
    """
    :class:`EpisodeRunner` on Ray actors: same ``run``, same results.

    :param spec: what each actor builds once (an agent folder, or a world-model env for CMA-ES candidates)
    :param workers: actors (None: one per cluster CPU, at most ``max_workers``)
    :param backend: cluster address, task timeout and attempts
    :param max_workers: cap on the default number of actors (the tasks of one ``run``)
    """

    def __init__(
        self, spec: AgentSpec, workers: int | None, backend: BackendConfig, max_workers: int | None = None
    ) -> None:
        # Actors may run in another working directory (or on another node): give them absolute paths.
        spec = dataclasses.replace(
            spec,
            agent_dir=None if spec.agent_dir is None else str(Path(spec.agent_dir).resolve()),
            world_model=None if spec.world_model is None else str(Path(spec.world_model).resolve()),
        )
        from sb3_worldmodel.parallel.ray import RayWorkers

        self._spec = spec
        self.pool: RayWorkers | None = RayWorkers(spec.build, _play, workers, backend, max_workers)
        self.workers = self.pool.workers

    def run(
        self, seeds: Sequence[int], deterministic: bool = True, params: Sequence[np.ndarray] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        :param seeds: episode seeds
        :param params: linear-controller parameter vectors: every one plays every seed
        :return: returns and lengths, shape (len(seeds),), or (len(params), len(seeds)) with ``params``
        """
        tasks, shape = episode_tasks(seeds, deterministic, params)
        parts = task_batches(len(tasks), self._spec)
        batches = [tasks[part] for part in parts]
        names = [_batch_name(part, tasks, len(seeds), params is not None) for part in parts]
        done: list[Any] = [None] * len(batches)
        for index, result in self.pool.imap_unordered(batches, names):
            done[index] = result
        return stack_results([result for batch in done for result in batch], shape)

    def run_each(self, seeds: Sequence[int], deterministic: bool = True) -> Iterator[tuple[int, float, int]]:
        """The agent on every seed, one (seed, return, length) as each episode ends (in no fixed order)."""
        tasks, _ = episode_tasks(seeds, deterministic)
        names = [f"episode seed {seed}" for seed, _, _ in tasks]
        for index, [(episode_return, length)] in self.pool.imap_unordered([[task] for task in tasks], names):
            yield tasks[index][0], episode_return, length

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool = None

    def __enter__(self) -> RayEpisodeRunner:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
