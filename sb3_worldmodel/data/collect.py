"""
Rollout collection (``sb3-wm collect``): the paper's Brownian random agent or a trained agent drives CarRacing-v3
while :class:`FrameRecorder` stores the preprocessed frames, actions, rewards and end flags.

Rollout i of ``collect --seed S`` uses seed S + i for the track, and for the Brownian noise, so a data set is the
same whatever the number of workers. Rollouts already on disk are skipped, so running it again resumes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import itertools
import json
import math
import os
import time
import traceback
import warnings
import zipfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_worldmodel.data.preprocessing import Preprocessing
from sb3_worldmodel.data.rollouts import (
    BROWNIAN_SIGMA,
    DATA_FORMAT,
    DATA_FORMAT_VERSION,
    MANIFEST_FILE,
    META_FILE,
    CorruptRolloutError,
    CorruptRolloutWarning,
    Rollout,
    RolloutWorkerError,
    manifest_entry,
    read_manifest,
    read_meta,
    rollout_name,
    write_manifest,
)
from sb3_worldmodel.envs.factory import make_car_racing
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import atomic_write, check_output_dir, resolve_path
from sb3_worldmodel.parallel.backend import BackendConfig, available_cpus, shutdown_pool, worker_context
from sb3_worldmodel.parallel.lifetime import die_with_parent_if_worker

PolicyLoader = Callable[[str], Any]
"""Loads an agent folder into something with ``wrap_env(env)``, SB3's ``predict`` and ``acts_deterministically`` (an
:class:`~sb3_worldmodel.agents.Agent`): :func:`sb3_worldmodel.agents.load_agent`. Picklable, for the workers."""


class FrameRecorder(gym.Wrapper):
    """
    Record what the raw env does, preprocessed, while the policy acts (possibly through its own wrappers on top).

    Put it directly on the raw env, under any observation wrappers of an agent: it stores the raw frames
    (resized with ``preprocessing``), the actions the env received, rewards and end flags, and passes
    everything through unchanged.

    :param env: a CarRacing-v3 env
    :param preprocessing: frame preprocessing applied before storing
    """

    def __init__(self, env: gym.Env, preprocessing: Preprocessing) -> None:
        super().__init__(env)
        self.preprocessing = preprocessing
        self._seed = 0
        self._clear()

    def _clear(self) -> None:
        self._frames: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []
        self._rewards: list[float] = []
        self._terminated: list[bool] = []
        self._truncated: list[bool] = []

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        frame, info = self.env.reset(seed=seed, options=options)
        self._clear()
        self._seed = -1 if seed is None else seed
        self._frames.append(self.preprocessing(frame))
        return frame, info

    def step(self, action):
        frame, reward, terminated, truncated, info = self.env.step(action)
        self._frames.append(self.preprocessing(frame))
        self._actions.append(np.asarray(action, dtype=np.float32))
        self._rewards.append(float(reward))
        self._terminated.append(bool(terminated))
        self._truncated.append(bool(truncated))
        return frame, reward, terminated, truncated, info

    def rollout(self) -> Rollout:
        """The episode recorded since the last reset."""
        action_dim = self.env.action_space.shape[0]
        return Rollout(
            frames=np.stack(self._frames),
            actions=np.stack(self._actions) if self._actions else np.zeros((0, action_dim), np.float32),
            rewards=np.asarray(self._rewards, dtype=np.float32),
            terminated=np.asarray(self._terminated, dtype=bool),
            truncated=np.asarray(self._truncated, dtype=bool),
            seed=self._seed,
        )


class BrownianPolicy:
    """
    The paper's random agent: the action does a random walk inside the action box,
    a_0 ~ U(box), a_{t+1} = clip(a_t + N(0, sigma^2)).

    :param action_space: a Box action space
    :param sigma: standard deviation of each step
    :param seed: seed of the walk
    """

    def __init__(self, action_space: gym.spaces.Box, sigma: float = BROWNIAN_SIGMA, seed: int = 0) -> None:
        self.low = action_space.low.astype(np.float64)
        self.high = action_space.high.astype(np.float64)
        self.sigma = sigma
        self.rng = np.random.default_rng(seed)
        self.action = self.rng.uniform(self.low, self.high)

    def __call__(self) -> np.ndarray:
        """The next action (the first call returns a_0)."""
        action = self.action
        self.action = np.clip(action + self.rng.normal(0.0, self.sigma, action.shape), self.low, self.high)
        return action.astype(np.float32)


@dataclass
class CollectConfig:
    """Settings of :func:`collect_rollouts` (``sb3-wm collect``)."""

    out: str
    """Rollout folder to write (created; a folder already holding rollouts is resumed)."""
    rollouts: int
    """Number of rollouts; rollout i uses seed ``seed + i``."""
    workers: int | None = None
    """Worker processes; None: the CPU count. 1 collects in this process."""
    policy: str = "brownian"
    """``"brownian"`` (random walk in the action box) or the folder of an agent from ``sb3-wm train``."""
    noise: float | None = None
    """Brownian step std (None: sqrt(1/50)); for an agent, std of Gaussian noise added to its actions (None: 0)."""
    deterministic: bool | None = None
    """An agent acts with its mean action (True) or by sampling, seeded per rollout (False); None: as its config says
    (its ``deterministic``, as ``sb3-wm evaluate`` acts)."""
    max_steps: int | None = None
    """Stop each rollout after this many steps (None: CarRacing's 1000)."""
    seed: int = 0
    """Seed of the first rollout."""
    stock_env: bool = False
    """Use stock CarRacing-v3 instead of the fast, pixel-identical version."""
    preprocessing: Preprocessing = field(default_factory=Preprocessing)
    """Frame preprocessing (the world model's); stored in meta.json and from there in the checkpoints."""
    progress: bool = True
    """Show a progress bar."""
    backend: BackendConfig | None = None
    """Where rollouts are collected (None: local worker processes; Ray: ``workers`` None is one actor per CPU)."""


@dataclass
class CollectSummary:
    """What :func:`collect_rollouts` did."""

    out: str
    """The rollout folder."""
    collected: int
    """Rollouts written by this run."""
    skipped: int
    """Rollouts already on disk (not collected again)."""
    frames: int
    """Env steps of the rollouts written by this run."""
    seconds: float
    """Wall time of the collection."""
    bytes: int
    """Bytes on disk of the rollouts written by this run."""
    mean_return: float
    """Mean return of the rollouts written by this run (nan if none)."""
    workers: int
    """Worker processes used."""

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("nan")

    @property
    def bytes_per_frame(self) -> float:
        return self.bytes / self.frames if self.frames else float("nan")

    def __str__(self) -> str:
        if not self.collected:
            return f"{self.out}: nothing to collect, all {self.skipped} rollouts are already on disk"
        text = (
            f"{self.out}: collected {self.collected} rollouts ({self.frames} steps) in {self.seconds:.1f} s "
            f"with {self.workers} worker(s), {self.frames_per_s:.0f} frames/s"
        )
        if self.collected:
            text += (
                f", {self.bytes / 1e6:.1f} MB ({self.bytes_per_frame:.0f} B/frame), mean return {self.mean_return:.1f}"
            )
        return text + f"; {self.skipped} already on disk"


@dataclass(frozen=True)
class _CollectorSpec:
    out: str
    policy: str
    noise: float
    deterministic: bool | None
    load_policy: PolicyLoader | None
    max_steps: int | None
    fast: bool
    preprocessing: dict[str, Any]


class _Collector:
    """Env (+ agent) of one worker; collects and writes rollouts by seed."""

    def __init__(self, spec: _CollectorSpec) -> None:
        self.spec = spec
        kwargs = {} if spec.max_steps is None else {"max_episode_steps": spec.max_steps}
        raw_env = make_car_racing(fast=spec.fast, **kwargs)
        self.recorder = FrameRecorder(raw_env, Preprocessing(**spec.preprocessing))
        self.agent = None
        self.env: gym.Env = self.recorder
        if spec.policy != "brownian":
            self.agent = _load_policy(spec.load_policy, spec.policy)
            self.env = self.agent.wrap_env(self.recorder)

    def rollout(self, seed: int) -> Rollout:
        """Collect the rollout of ``seed`` (in memory)."""
        return self._brownian(seed) if self.agent is None else self._agent(seed)

    def collect(self, seed: int) -> dict[str, Any]:
        rollout = self.rollout(seed)
        path = Path(self.spec.out) / rollout_name(seed)
        rollout.save(path)
        entry = manifest_entry(rollout, self.spec.policy)
        entry["bytes"] = path.stat().st_size
        return entry

    def _brownian(self, seed: int) -> Rollout:
        policy = BrownianPolicy(self.recorder.action_space, self.spec.noise, seed)
        self.recorder.reset(seed=seed)
        done = False
        while not done:
            _, _, terminated, truncated, _ = self.recorder.step(policy())
            done = terminated or truncated
        return self.recorder.rollout()

    def _agent(self, seed: int) -> Rollout:
        import torch

        rng = np.random.default_rng(seed)
        space = self.env.action_space
        obs, _ = self.env.reset(seed=seed)
        torch.manual_seed(seed)  # a sampling agent's draws, as evaluate's episodes seed them
        done = False
        while not done:
            action, _ = self.agent.predict(obs, deterministic=self.spec.deterministic)
            if self.spec.noise > 0:
                action = np.clip(action + rng.normal(0.0, self.spec.noise, np.shape(action)), space.low, space.high)
            obs, _, terminated, truncated, _ = self.env.step(action)
            done = terminated or truncated
        return self.recorder.rollout()

    def close(self) -> None:
        self.env.close()


def _load_policy(load_policy: PolicyLoader | None, agent_dir: str) -> Any:
    if load_policy is None:
        raise UserError(
            f"policy '{agent_dir}': collecting with an agent needs its loader (collect_rollouts(..., "
            "load_policy=sb3_worldmodel.agents.load_agent))"
        )
    return load_policy(agent_dir)


_WORKER: _Collector | None = None
_WORKER_INIT_ERROR = ""


def _worker_init(spec: _CollectorSpec) -> None:
    global _WORKER, _WORKER_INIT_ERROR
    import cv2
    import torch

    die_with_parent_if_worker()  # never outlive the collect that started this worker, however it ends
    torch.set_num_threads(1)  # one process per core already: no thread pools fighting over the cores
    cv2.setNumThreads(1)
    # A raising initializer only gives the main process a BrokenProcessPool without the cause: keep the error
    # and raise it from the first task, which names the rollout.
    try:
        _WORKER = _Collector(spec)
    except Exception as exc:
        _WORKER = None
        _WORKER_INIT_ERROR = f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"


def _worker_collect(index_seed: tuple[int, int]) -> dict[str, Any]:
    index, seed = index_seed
    try:
        if _WORKER is None:
            raise RuntimeError(f"the worker could not create its env or agent: {_WORKER_INIT_ERROR}")
        return _WORKER.collect(seed)
    except UserError as exc:
        raise UserError(f"rollout {index} (seed {seed}): {exc}") from None
    except Exception as exc:
        raise RolloutWorkerError(
            f"rollout {index} (seed {seed}) failed in a worker: {type(exc).__name__}: {exc}", traceback.format_exc()
        ) from None


def _collect_in_process(spec: _CollectorSpec, todo: list[tuple[int, int]]) -> Iterator[dict[str, Any]]:
    collector = _Collector(spec)
    try:
        for index, seed in todo:
            try:
                yield collector.collect(seed)
            except UserError as exc:
                raise UserError(f"rollout {index} (seed {seed}): {exc}") from None
            except Exception as exc:
                raise RolloutWorkerError(
                    f"rollout {index} (seed {seed}) failed: {type(exc).__name__}: {exc}", traceback.format_exc()
                ) from exc
    finally:
        collector.close()


def _collect_in_pool(spec: _CollectorSpec, todo: list[tuple[int, int]], workers: int) -> Iterator[dict[str, Any]]:
    # ProcessPoolExecutor rather than multiprocessing.Pool: a worker that dies (OOM-killed, segfault) raises
    # BrokenProcessPool here instead of hanging the pool.
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    executor = ProcessPoolExecutor(workers, mp_context=worker_context(), initializer=_worker_init, initargs=(spec,))
    pending_tasks = iter(todo)
    running: dict[Any, tuple[int, int]] = {}
    stopped_early = True  # an error, an interrupt or a consumer that stopped reading: end the workers at once
    try:
        # Keep 2 tasks per worker in flight, so an error stops the run without many rollouts queued.
        for task in itertools.islice(pending_tasks, 2 * workers):
            running[executor.submit(_worker_collect, task)] = task
        while running:
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                index, seed = running.pop(future)
                try:
                    result = future.result()
                except BrokenProcessPool as exc:
                    raise RolloutWorkerError(
                        f"rollout {index} (seed {seed}): a worker process died ({exc})", traceback.format_exc()
                    ) from None
                yield result
                for task in itertools.islice(pending_tasks, 1):
                    running[executor.submit(_worker_collect, task)] = task
        stopped_early = False
    finally:
        shutdown_pool(executor, kill_workers=stopped_early)


@contextlib.contextmanager
def _folder_lock(folder: Path) -> Iterator[None]:
    try:
        import fcntl
    except ImportError:  # not on POSIX: no lock
        yield
        return
    with open(folder / ".collect.lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            raise UserError(f"out '{folder}': another sb3-wm collect is writing into this folder") from exc
        yield


def _collection_meta(config: CollectConfig, policy: str, noise: float, deterministic: bool | None) -> dict[str, Any]:
    from sb3_worldmodel._version import __version__

    return {
        "format": DATA_FORMAT,
        "format_version": DATA_FORMAT_VERSION,
        "preprocessing": dataclasses.asdict(config.preprocessing),
        "policy": policy,
        "noise": noise,
        "deterministic": deterministic,
        "max_steps": config.max_steps,
        "env": {"id": "CarRacing-v3", "fast": not config.stock_env},
        "package_version": __version__,
    }


def _check_resumable(folder: Path, meta: dict[str, Any]) -> None:
    old = read_meta(folder)
    # folders from before the setting: their agents acted with the mean action
    old.setdefault("deterministic", None if old.get("policy") == "brownian" else True)
    for key in ("policy", "noise", "deterministic", "max_steps"):
        if old.get(key) != meta[key]:
            raise UserError(
                f"out '{folder}': was collected with {key} {old.get(key)}, this run asks for {meta[key]}; "
                "use the same settings to add rollouts, or another out"
            )
    if old.get("preprocessing") != meta["preprocessing"]:
        raise UserError(
            f"out '{folder}': was collected with preprocessing {old.get('preprocessing')}, "
            f"this run uses {meta['preprocessing']}; use another out"
        )


def _is_complete(path: Path) -> bool:
    return path.is_file() and zipfile.is_zipfile(path)


def _validate_collect(config: CollectConfig, load_policy: PolicyLoader | None) -> tuple[str, float, bool | None, int]:
    if config.rollouts <= 0:
        raise UserError(f"rollouts: must be a positive integer, got {config.rollouts}")
    if config.workers is not None and config.workers <= 0:
        raise UserError(f"workers: must be a positive integer, got {config.workers}")
    if config.max_steps is not None and config.max_steps <= 0:
        raise UserError(f"max_steps: must be a positive integer, got {config.max_steps}")
    if config.seed < 0:
        raise UserError(f"seed: must be >= 0, got {config.seed}")
    if config.noise is not None and not (math.isfinite(config.noise) and config.noise >= 0):
        raise UserError(f"noise: must be a finite number >= 0, got {config.noise}")
    if config.policy == "brownian":
        if config.deterministic is not None:
            raise UserError("deterministic: only an agent policy can be told how to act; brownian has one way")
        policy, noise = "brownian", BROWNIAN_SIGMA if config.noise is None else config.noise
        deterministic = None
    else:
        agent_dir = resolve_path(config.policy)
        if not agent_dir.is_dir():
            raise UserError(f"policy '{config.policy}': neither 'brownian' nor an agent folder (or pretrained:NAME)")
        policy, noise = str(agent_dir.resolve()), 0.0 if config.noise is None else config.noise
        agent = _load_policy(load_policy, policy)  # fail here, with a clear message, rather than in every worker
        deterministic = agent.acts_deterministically(config.deterministic)
    return policy, noise, deterministic, max(1, config.workers or available_cpus())


def collect_rollouts(config: CollectConfig, load_policy: PolicyLoader | None = None) -> CollectSummary:
    """
    Collect rollouts into ``config.out``; rollouts already there are skipped, so running it again resumes.

    :param config: what to collect
    :param load_policy: loads ``config.policy`` when it is an agent folder (:func:`sb3_worldmodel.agents.load_agent`)
    :return: counts, speed and size of what this run wrote
    :raises UserError: a bad setting, or a folder collected with other settings
    :raises RolloutWorkerError: a rollout failed (message: its index, its seed and the cause)
    """
    from tqdm.auto import tqdm

    policy, noise, deterministic, workers = _validate_collect(config, load_policy)
    on_ray = config.backend is not None and config.backend.name == "ray"
    if on_ray:
        import sb3_worldmodel.parallel.ray  # noqa: F401  (fails now, with the install hint, if Ray is missing)
    folder = check_output_dir(config.out, f"out '{config.out}'")
    folder.mkdir(parents=True, exist_ok=True)
    meta = _collection_meta(config, policy, noise, deterministic)
    with _folder_lock(folder):
        if (folder / META_FILE).exists():
            _check_resumable(folder, meta)
        else:
            atomic_write(folder / META_FILE, lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2) + "\n"))
        for stale in folder.glob(".*.tmp"):  # atomic_write's temporaries left by a killed run; safe under the lock
            stale.unlink(missing_ok=True)

        entries = read_manifest(folder)
        todo: list[tuple[int, int]] = []
        for index in range(config.rollouts):
            seed = config.seed + index
            path = folder / rollout_name(seed)
            if not _is_complete(path):
                if path.exists():
                    warnings.warn(f"{path}: not a complete rollout file; collecting it again", CorruptRolloutWarning, 2)
                todo.append((index, seed))
            elif path.name not in entries:  # written by a run killed before its manifest line
                try:
                    entries[path.name] = manifest_entry(Rollout.load(path), policy)
                except CorruptRolloutError as exc:
                    warnings.warn(f"{exc}; collecting it again", CorruptRolloutWarning, 2)
                    todo.append((index, seed))

        spec = _CollectorSpec(
            str(folder),
            policy,
            noise,
            deterministic,
            load_policy,
            config.max_steps,
            not config.stock_env,
            meta["preprocessing"],
        )
        workers = min(workers, max(1, len(todo)))
        frames = size = 0
        returns: list[float] = []
        start = time.perf_counter()
        if todo:
            if on_ray:
                results = RayRolloutCollector(spec, todo, config.workers, config.backend)
                workers = results.workers
            elif workers == 1:
                results = _collect_in_process(spec, todo)
            else:
                results = _collect_in_pool(spec, todo, workers)
            bar = tqdm(total=len(todo), unit="rollout", desc="collect", disable=not config.progress, dynamic_ncols=True)
            try:
                with open(folder / MANIFEST_FILE, "a") as manifest:
                    for entry in results:
                        size += entry.pop("bytes")
                        frames += entry["length"]
                        returns.append(entry["return"])
                        entries[entry["file"]] = entry
                        manifest.write(json.dumps(entry) + "\n")
                        manifest.flush()
                        bar.update()
                        bar.set_postfix(frames_s=f"{frames / (time.perf_counter() - start):.0f}")
            finally:
                bar.close()
                if hasattr(results, "close"):
                    results.close()
        write_manifest(folder, entries)  # sorted, also when a killed run left every file but an unsorted manifest
        seconds = time.perf_counter() - start
    return CollectSummary(
        out=str(folder),
        collected=len(returns),
        skipped=config.rollouts - len(todo),
        frames=frames,
        seconds=seconds,
        bytes=size,
        mean_return=float(np.mean(returns)) if returns else float("nan"),
        workers=workers,
    )


def _rollout_bytes(collector: _Collector, seed: int) -> tuple[dict[str, Any], bytes]:
    rollout = collector.rollout(seed)
    return manifest_entry(rollout, collector.spec.policy), rollout.to_bytes()


def _make_collector(spec: _CollectorSpec) -> _Collector:
    import cv2

    cv2.setNumThreads(1)
    return _Collector(spec)


class RayRolloutCollector:
    """
    Rollouts collected on Ray actors and written into ``spec.out`` here, in the driver (atomically), as they finish:
    an iterator of manifest entries (with ``bytes``), like the process pool's. Rollouts come back to the driver, so
    ``collect --out`` needs no shared filesystem.

    :param spec: the collector spec (output folder, policy, noise, env)
    :param todo: (rollout index, seed) pairs
    :param workers: actors (None: one per cluster CPU, at most one per rollout)
    :param backend: cluster address, task timeout and attempts
    :raises RolloutWorkerError: (while iterating) a rollout failed: its index, its seed and the cause
    """

    def __init__(
        self, spec: _CollectorSpec, todo: Sequence[tuple[int, int]], workers: int | None, backend: BackendConfig
    ) -> None:
        from sb3_worldmodel.parallel import ray as ray_backend

        self._ray = ray_backend
        self.spec, self.todo = spec, list(todo)
        build = functools.partial(_make_collector, spec)
        self.pool: ray_backend.RayWorkers | None = ray_backend.RayWorkers(
            build, _rollout_bytes, workers, backend, max_workers=len(self.todo)
        )
        self.workers = self.pool.workers
        self._entries = self._run()

    def _run(self) -> Iterator[dict[str, Any]]:
        names = [f"rollout {index} (seed {seed})" for index, seed in self.todo]
        seeds = [seed for _, seed in self.todo]
        try:
            for index, (entry, data) in self.pool.imap_unordered(seeds, names):
                path = Path(self.spec.out) / rollout_name(seeds[index])
                atomic_write(path, lambda tmp, data=data: Path(tmp).write_bytes(data))
                entry["bytes"] = os.path.getsize(path)
                yield entry
        except self._ray.RayTaskFailedError as exc:
            raise RolloutWorkerError(str(exc), exc.remote_traceback) from None

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return self._entries

    def __next__(self) -> dict[str, Any]:
        return next(self._entries)

    def close(self) -> None:
        self._entries.close()
        if self.pool is not None:
            self.pool.close()
            self.pool = None
