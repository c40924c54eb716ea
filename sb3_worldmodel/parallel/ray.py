"""
``--backend ray``: CMA-ES candidates, evaluation episodes and rollouts on Ray actors, on this machine or a cluster.

Imported only when the Ray backend is chosen, and the only module that imports Ray (an optional extra:
``pip install -e ".[ray]"``). Its users bring their own work: :class:`ActorPool` runs ``task(state, item)`` on
actors that each ran ``build()`` once (the episode runner of :mod:`sb3_worldmodel.agents.episodes`, the rollout
collector of :mod:`sb3_worldmodel.data.collect`).

Like a pool worker, each actor builds its env and loads the world model or agent once, then runs one task at a
time: one episode or one rollout, a function of its seed alone, so results equal the process backend's whichever
actor runs what. Paths (world model, agent folder) must be readable at the same path on every node; rollouts come
back to the driver, which writes them, so ``collect --out`` needs no shared filesystem.

Failures. A task whose actor dies (crash, OOM kill, lost node) or that runs past ``task_timeout`` is resubmitted,
and its actor replaced by a fresh one; after ``max_attempts`` such failures of one task the run stops with an
error naming the task and the last cause. This is our own resubmission rather than Ray's ``max_task_retries``: Ray
has no timeout for running actor tasks, and counting per task lets the error name it. An exception raised by the
task itself (a bug, a bad file) is not retried, since the same seed would fail the same way; it is re-raised with
the task's name.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from sb3_worldmodel.errors import UserError

try:
    import ray
    from ray.exceptions import RayError, RayTaskError
except ImportError:
    raise UserError('backend ray needs Ray, which is not installed: pip install -e ".[ray]"') from None

from sb3_worldmodel.parallel.backend import BackendConfig


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""


def _kill(actor: Any) -> None:
    with contextlib.suppress(RayError):  # already gone
        ray.kill(actor, no_restart=True)


class RayTaskFailedError(RuntimeError):
    """
    A Ray task failed: it raised, or its worker died or it timed out ``max_attempts`` times.

    :param message: names the task (rollout index and seed, candidate, episode seed) and the cause
    :param remote_traceback: the worker's traceback, when the task raised
    """

    def __init__(self, message: str, remote_traceback: str = "") -> None:
        super().__init__(message)
        self.remote_traceback = remote_traceback


def connect(address: str | None = None) -> bool:
    """
    Join the Ray cluster at ``address`` (None: ``RAY_ADDRESS``, else start a local instance), unless this process
    already did.

    :return: whether this call started the connection (then its owner shuts it down)
    :raises UserError: no cluster at ``address``
    """
    if ray.is_initialized():
        return False
    check_address(address)
    try:
        ray.init(address=address, logging_level=logging.WARNING, log_to_driver=True)
    except ConnectionError as exc:
        raise UserError(f"ray_address {address}: cannot connect to a Ray cluster ({exc})") from None
    return True


def check_address(address: str | None) -> None:
    """
    Fail fast on a cluster address where nothing listens: ``ray.init`` would retry for minutes.

    :param address: as for :func:`connect` (None: ``RAY_ADDRESS`` if set, else nothing to check)
    :raises UserError: no cluster found, or nothing listening at the address
    """
    given = address or os.environ.get("RAY_ADDRESS") or None
    if given is None:
        return
    try:
        from ray._private.services import canonicalize_bootstrap_address  # private: skip the check if it moved

        target = given.removeprefix("ray://") if given.startswith("ray://") else canonicalize_bootstrap_address(given)
    except ConnectionError as exc:  # "auto" and no cluster on this node
        raise UserError(f"ray_address {given}: {str(exc).rstrip('.')}; start one with `ray start --head`") from None
    except Exception:
        return
    if target is None:
        return
    host, _, port = target.rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except (OSError, ValueError) as exc:
        raise UserError(
            f"ray_address {given}: no Ray cluster answers at {target} ({exc}); start one with `ray start --head`"
        ) from None


def cluster_cpus() -> int:
    """CPUs of the cluster (each actor takes one)."""
    return max(1, int(ray.cluster_resources().get("CPU", 1)))


class _Worker:
    """
    An actor: builds its state once (an env and an agent or a world model, a rollout collector), then runs
    ``task(state, item)`` for each item it is sent. An error while building is raised by ``ready`` with its type.
    """

    def __init__(self, build: Callable[[], Any], task: Callable[[Any, Any], Any]) -> None:
        import torch

        torch.set_num_threads(1)  # one actor per CPU already, as in the process pools
        self.task, self.state, self.error = task, None, None
        try:
            self.state = build()
        except Exception as exc:  # raised from ready(): Ray would otherwise report a dead actor, not the cause
            self.error = exc

    def ready(self) -> str:
        if self.error is not None:
            raise self.error
        return ray.util.get_node_ip_address()

    def run(self, item: Any) -> Any:
        return self.task(self.state, item)


@dataclass
class _Slot:
    """One actor of a pool and what it is doing: starting (``task`` None, ``ref`` its ready call), busy or idle."""

    actor: Any
    ref: Any = None
    task: int | None = None
    since: float = 0.0
    ready: bool = False
    start_failures: int = 0


class ActorPool:
    """
    ``size`` actors, each building its state once with ``build()``; runs ``task(state, item)`` for named items on
    them, with resubmission on failure.

    :param build: makes an actor's state (picklable: it travels to the actors)
    :param task: runs one item on a state (picklable)
    :param size: number of actors
    :param backend: task timeout and attempts
    """

    def __init__(self, build: Callable[[], Any], task: Callable[[Any, Any], Any], size: int, backend: BackendConfig):
        # Restarts are ours (a fresh actor, placed wherever Ray finds a CPU), so Ray's own are off.
        self._cls = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(_Worker)
        self._args = [ray.put(build), ray.put(task)]
        self.timeout, self.start_timeout = backend.timeout, backend.start_timeout
        self.max_attempts = backend.max_attempts
        self.retries = 0
        """Tasks resubmitted after their worker died or they timed out, over the pool's life."""
        self.slots = [self._start(_Slot(None)) for _ in range(size)]

    def _start(self, slot: _Slot) -> _Slot:
        slot.actor = self._cls.remote(*self._args)
        slot.ref, slot.task, slot.since, slot.ready = slot.actor.ready.remote(), None, time.monotonic(), False
        return slot

    def _replace(self, slot: _Slot) -> None:
        _kill(slot.actor)
        self._start(slot)

    def imap_unordered(self, tasks: Sequence[Any], names: Sequence[str]) -> Iterator[tuple[int, Any]]:
        """
        Run every task on an actor; yield (task index, result) as they finish.

        :param names: one per task, for errors ("rollout 3 (seed 3)")
        :raises RayTaskFailedError: a task raised, or failed ``max_attempts`` times
        :raises UserError: a task raised one (a bad file, ...): re-raised with the task's name
        """
        pending = deque(range(len(tasks)))
        attempts = [0] * len(tasks)
        left = len(tasks)
        try:
            while left:
                for slot in self.slots:
                    if slot.ready and slot.task is None and pending:
                        slot.task = pending.popleft()
                        slot.ref = slot.actor.run.remote(tasks[slot.task])
                        slot.since = time.monotonic()
                waiting = {slot.ref: slot for slot in self.slots if slot.ref is not None}
                # Running tasks time out; actors still starting only while none is ready: the others may wait
                # for a free CPU, which is no failure while the run makes progress.
                now = time.monotonic()
                if self._any_ready():
                    running = [s.since for s in waiting.values() if s.task is not None]
                    deadline = min(running, default=now) + self.timeout
                else:
                    deadline = min((s.since for s in waiting.values()), default=now) + self.start_timeout
                wait_s = max(0.0, deadline - now)
                done, _ = ray.wait(list(waiting), num_returns=1, timeout=wait_s)
                for ref in done:
                    slot = waiting[ref]
                    task, slot.ref, slot.task = slot.task, None, None
                    try:
                        result = ray.get(ref)
                    except RayTaskError as exc:  # the task or the actor's constructor raised: not retried
                        raise self._task_error(exc, "starting a Ray worker" if task is None else names[task]) from None
                    except RayError as exc:  # the actor, its worker process or its node died
                        self._failed(slot, task, f"{type(exc).__name__}: {_first_line(exc)}", attempts, pending, names)
                        continue
                    if task is None:
                        slot.ready, slot.start_failures = True, 0
                    else:
                        left -= 1
                        yield task, result
                now = time.monotonic()
                for slot in self.slots:
                    if slot.task is not None and now - slot.since > self.timeout:
                        cause = f"timed out after {self.timeout:g} s (task_timeout)"
                        self._failed(slot, slot.task, cause, attempts, pending, names)
                if not self._any_ready() and all(now - slot.since > self.start_timeout for slot in self.slots):
                    raise RayTaskFailedError(
                        f"no Ray worker started within {self.start_timeout:g} s; does the cluster have a free CPU "
                        "(`ray status`), and sb3-worldmodel installed on every node?"
                    )
        finally:
            for slot in self.slots:
                if slot.task is not None:  # abandoned mid-task (an error, or the consumer stopped): start afresh
                    self._replace(slot)

    def _any_ready(self) -> bool:
        return any(slot.ready for slot in self.slots)

    def _failed(
        self, slot: _Slot, task: int | None, cause: str, attempts: list[int], pending: deque, names: Sequence[str]
    ) -> None:
        if task is None:
            slot.start_failures += 1
            if slot.start_failures >= self.max_attempts:
                raise RayTaskFailedError(f"a Ray worker died {slot.start_failures} times while starting; last: {cause}")
        else:
            attempts[task] += 1
            if attempts[task] >= self.max_attempts:
                raise RayTaskFailedError(f"{names[task]}: failed {attempts[task]} times on Ray workers; last: {cause}")
            pending.appendleft(task)
            self.retries += 1
        self._replace(slot)

    @staticmethod
    def _task_error(exc: RayTaskError, name: str) -> Exception:
        cause = exc.cause
        if isinstance(cause, UserError):
            return UserError(f"{name}: {cause}")
        text = f"{type(cause).__name__}: {cause}" if cause is not None else _first_line(exc)
        return RayTaskFailedError(f"{name} failed on a Ray worker: {text}", str(exc))

    def close(self) -> None:
        for slot in self.slots:
            _kill(slot.actor)
        self.slots = []


class RayWorkers(ActorPool):
    """
    An :class:`ActorPool` on a Ray connection, which it opens when this process has none (then ``close`` shuts
    both down): what the episode runner and the rollout collector run on.

    :param build: makes an actor's state (picklable)
    :param task: runs one item on a state (picklable)
    :param workers: actors (None: one per cluster CPU, at most ``max_workers``)
    :param backend: cluster address, task timeout and attempts
    :param max_workers: cap on the default number of actors (the tasks of one run)
    """

    def __init__(
        self,
        build: Callable[[], Any],
        task: Callable[[Any, Any], Any],
        workers: int | None,
        backend: BackendConfig,
        max_workers: int | None = None,
    ) -> None:
        self._owns_ray = connect(backend.ray_address)
        if workers is None:
            workers = min(cluster_cpus(), max_workers or cluster_cpus())
        self.workers = workers
        super().__init__(build, task, workers, backend)

    def close(self) -> None:
        super().close()
        if self._owns_ray:
            ray.shutdown()
            self._owns_ray = False
