"""Where worker tasks run: local worker processes or Ray actors (:mod:`sb3_worldmodel.parallel.ray`)."""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

from sb3_worldmodel.errors import UserError

BACKENDS = ("process", "ray")
WORKER_PRELOAD = (
    "sb3_worldmodel.agents.episodes",
    "sb3_worldmodel.agents.policies",
    "sb3_worldmodel.agents.pixels",
    "sb3_worldmodel.data.collect",
    "sb3_worldmodel.envs.car_racing",
    "stable_baselines3",
    "sb3_contrib",
    "torch._dynamo",
)
"""Modules the forkserver imports once, so that each worker forked from it starts without importing them. torch's
optimizers import ``torch._dynamo`` when the first one is built (every SB3 model, even one loaded only to act):
2 to 4 s per worker otherwise (docs/performance.md). The env (Box2D, pygame), the networks and sb3-contrib are named
too: the modules above import them only where an env is made or a model loaded, not when they are imported."""
DEFAULT_TASK_TIMEOUT = 600.0  # seconds; a full 1000-step episode or rollout takes a few seconds on one core


@dataclass(frozen=True)
class BackendConfig:
    """
    Where worker tasks (CMA-ES candidate episodes, evaluation episodes, rollouts) run: local worker processes, or
    Ray actors on this machine or a cluster (:mod:`sb3_worldmodel.parallel.ray`, ``pip install -e ".[ray]"``).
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
            raise UserError(f"backend: unknown backend {self.name!r}; choose one of {', '.join(BACKENDS)}")
        if self.name != "ray":
            for setting, value in (("ray_address", self.ray_address), ("task_timeout", self.task_timeout)):
                if value is not None:
                    raise UserError(f"{setting} is for backend ray, not {self.name}")
        if self.task_timeout is not None and not (0 < self.task_timeout < float("inf")):
            raise UserError(f"task_timeout: must be a positive number of seconds, got {self.task_timeout}")
        if not (0 < self.start_timeout < float("inf")):
            raise UserError(f"start_timeout must be a positive number of seconds, got {self.start_timeout}")
        if self.max_attempts < 1:
            raise UserError(f"max_attempts must be >= 1, got {self.max_attempts}")

    @property
    def timeout(self) -> float:
        """The task timeout in seconds."""
        return DEFAULT_TASK_TIMEOUT if self.task_timeout is None else float(self.task_timeout)


def available_cpus() -> int:
    """CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def default_workers(tasks: int) -> int:
    """One worker per CPU core, at most one per task."""
    return max(1, min(available_cpus(), tasks))


def worker_context() -> multiprocessing.context.BaseContext:
    """
    The multiprocessing context of local worker pools: "forkserver" where the platform has it (as SB3's
    SubprocVecEnv), else "spawn". Never plain "fork": the parent may already run torch/OpenMP threads, which a
    forked child can deadlock on. The forkserver, started once per process by the first pool, imports
    :data:`WORKER_PRELOAD` before any torch op runs; each worker forked from it then starts without importing
    torch and SB3 afresh (about 10 s for a pool of 2 on this project's 2 slow cores; docs/performance.md).
    """
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(WORKER_PRELOAD))  # no effect once the server runs: it has them then
    return context


def shutdown_pool(executor: ProcessPoolExecutor, kill_workers: bool) -> None:
    """
    Shut a local worker pool down. ``kill_workers`` (the run is unwinding from an error or an interrupt): end the
    workers now instead of waiting for the tasks they are running, which can take minutes (a CMA-ES batch of
    full episodes). Workers write files under temporary names only, so a killed one loses nothing.
    """
    if kill_workers:
        # The pool's own processes; Python 3.14's executor.terminate_workers() does the same.
        for process in list((getattr(executor, "_processes", None) or {}).values()):
            process.kill()
    executor.shutdown(wait=True, cancel_futures=True)
