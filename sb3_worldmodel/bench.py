"""`sb3-wm bench`: speed measured as ratios from one run (never asserted in tests)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from sb3_worldmodel.data.collect import CollectConfig, collect_rollouts
from sb3_worldmodel.data.datasets import FrameDataset
from sb3_worldmodel.data.rollouts import open_rollout_dirs
from sb3_worldmodel.envs.factory import make_car_racing
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.models.device import resolve_device
from sb3_worldmodel.models.vae import ConvVAE, frames_to_tensor, vae_loss
from sb3_worldmodel.models.world_model import WorldModel, init_world_model


@dataclass
class BenchRow:
    """One measured figure."""

    section: str
    name: str
    value: float
    unit: str
    note: str = ""


@dataclass
class BenchReport:
    """Every row of one ``sb3-wm bench`` run plus the machine it ran on."""

    rows: list[BenchRow] = field(default_factory=list)

    def add(self, section: str, name: str, value: float, unit: str, note: str = "") -> None:
        self.rows.append(BenchRow(section, name, value, unit, note))

    def to_markdown(self) -> str:
        lines = [f"Machine: {machine_description()}", ""]
        section = None
        for row in self.rows:
            if row.section != section:
                section = row.section
                lines += ["", f"### {section}", "", "| measure | value | unit | note |", "|---|---:|---|---|"]
            value = f"{row.value:,.0f}" if abs(row.value) >= 100 else f"{row.value:.3g}"
            lines.append(f"| {row.name} | {value} | {row.unit} | {row.note} |")
        return "\n".join(lines).replace("\n\n\n", "\n\n") + "\n"


def machine_description() -> str:
    import gymnasium
    import stable_baselines3

    return (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} logical cores, Python "
        f"{platform.python_version()}, torch {torch.__version__} ({torch.get_num_threads()} threads), "
        f"gymnasium {gymnasium.__version__}, stable-baselines3 {stable_baselines3.__version__}"
    )


def _best_rate(work: Callable[[], int], repeats: int) -> float:
    """Items per second of the fastest of ``repeats`` runs of ``work`` (which returns its item count)."""
    best = 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        items = work()
        best = max(best, items / (time.perf_counter() - start))
    return best


def recorded_frames(count: int, seed: int = 0) -> np.ndarray:
    """Real CarRacing-v3 frames (past the start zoom) under random actions, for world-model timings."""
    import gymnasium as gym

    env = gym.make("CarRacing-v3")
    env.reset(seed=seed)
    env.action_space.seed(seed)
    frames = []
    while len(frames) < count:
        frame, _, terminated, truncated, _ = env.step(env.action_space.sample())
        frames.append(frame)
        if terminated or truncated:
            env.reset()
    env.close()
    return np.stack(frames)


def bench_world_model(report: BenchReport, world_model: WorldModel, steps: int = 200, repeats: int = 3) -> None:
    """Per-env wrapper cost vs one batched encode + LSTM step for n_envs 1, 2, 8; encode images/s."""
    section = "World-model wrapper cost per env step (1 torch thread, as in SubprocVecEnv workers)"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        frames = recorded_frames(8 * 4)
        action = np.array([0.0, 0.5, 0.0], dtype=np.float32)
        for n_envs in (1, 2, 8):
            batch = frames[:n_envs]
            actions = np.tile(action, (n_envs, 1))

            def per_env(batch=batch) -> int:
                states = [world_model.initial_state(1) for _ in batch]
                zs = [world_model.encode(frame[None]) for frame in batch]
                for _ in range(steps):
                    for i, frame in enumerate(batch):
                        states[i] = world_model.step(zs[i], action, states[i])
                        zs[i] = world_model.encode(frame[None])
                return steps * len(batch)

            def batched(batch=batch, actions=actions) -> int:
                state = world_model.initial_state(len(batch))
                z = world_model.encode(batch)
                for _ in range(steps):
                    state = world_model.step(z, actions, state)
                    z = world_model.encode(batch)
                return steps * len(batch)

            per_env_rate = _best_rate(per_env, repeats)
            batched_rate = _best_rate(batched, repeats)
            report.add(section, f"per-env wrapper, n_envs={n_envs}", 1e6 / per_env_rate, "us / env step")
            report.add(
                section,
                f"VecWorldModel (batched), n_envs={n_envs}",
                1e6 / batched_rate,
                "us / env step",
                f"{batched_rate / per_env_rate:.2f}x per-env",
            )
        section = "VAE encode (preprocessing included)"
        for batch_size in (1, 32):
            batch = frames[:batch_size]
            rate = _best_rate(lambda batch=batch: sum(len(world_model.encode(batch)) for _ in range(20)), repeats)
            report.add(section, f"encode, batch {batch_size}, 1 thread", rate, "images/s")
    finally:
        torch.set_num_threads(threads)


def run_bench(sections: list[str] | None = None, quick: bool = False) -> BenchReport:
    """
    Run the benchmark sections (all by default) and return their rows.

    :param sections: subset of :data:`SECTIONS` to run
    :param quick: fewer steps and repeats (for a smoke run; figures are noisier)
    """
    report = BenchReport()
    chosen = sections or list(SECTIONS)
    for name in chosen:
        SECTIONS[name](report, quick)
    return report


def bench_env(report: BenchReport, steps: int = 1000, repeats: int = 3) -> None:
    """Stock vs fast CarRacing-v3 steps/s, interleaved (stock, fast, stock, ...) so drift hits both; medians."""
    section = "CarRacing-v3 steps/s on one core (random actions)"
    stock, fast = [], []
    for repeat in range(repeats):
        stock.append(bench_env_steps(False, steps, seed=repeat))
        fast.append(bench_env_steps(True, steps, seed=repeat))
    stock_rate, fast_rate = float(np.median(stock)), float(np.median(fast))
    report.add(section, "gymnasium CarRacing-v3", stock_rate, "steps/s", f"median of {repeats}")
    report.add(section, "fast CarRacing-v3 (pixel-identical)", fast_rate, "steps/s", f"median of {repeats}")
    ratios = [f / s for f, s in zip(fast, stock, strict=True)]
    report.add(section, "fast / stock", float(np.median(ratios)), "x", "median of the per-repeat ratios")


def _env_section(report: BenchReport, quick: bool) -> None:
    bench_env(report, steps=100 if quick else 1000, repeats=1 if quick else 5)


def _world_model_section(report: BenchReport, quick: bool) -> None:
    bench_world_model(report, init_world_model(0), steps=20 if quick else 200, repeats=1 if quick else 3)


def bench_dream(
    report: BenchReport,
    world_model: WorldModel,
    batches: Sequence[int] = (1, 16),
    steps: int = 200,
    repeats: int = 3,
    fast_env: bool = True,
) -> None:
    """
    Dream steps/s (:class:`~sb3_worldmodel.dream.WorldModelDreamVecEnv`) against real env steps/s at the same batch
    (``n`` fast CarRacing-v3 envs in one process under :class:`VecWorldModel`: env step, encode, LSTM step); one torch
    thread, random actions, episodes restarting as they end in both.
    """
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_worldmodel.dream import WorldModelDreamVecEnv
    from sb3_worldmodel.envs.factory import make_raw_env
    from sb3_worldmodel.wrappers import VecWorldModel

    section = "Dream vs real env steps/s at equal batch (1 torch thread, random actions)"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    starts = recorded_frames(16)
    try:
        for n in batches:
            rng = np.random.default_rng(0)

            def run(venv, n=n, rng=rng) -> int:
                venv.reset()
                low, high = venv.action_space.low, venv.action_space.high
                for _ in range(steps):
                    venv.step(rng.uniform(low, high, size=(n, len(low))).astype(np.float32))
                return steps * n

            dream = WorldModelDreamVecEnv(world_model, n, starts=starts, seed=0)
            dream_rate = _best_rate(lambda dream=dream: run(dream), repeats)
            real = VecWorldModel(DummyVecEnv([lambda: make_raw_env(fast_env)] * n), world_model)
            real_rate = _best_rate(lambda real=real: run(real), repeats)
            real.close()
            report.add(section, f"real env + world model, batch {n}", real_rate, "steps/s", "fast CarRacing-v3")
            report.add(section, f"dream, batch {n}", dream_rate, "steps/s")
            report.add(section, f"dream / real, batch {n}", dream_rate / real_rate, "x")
    finally:
        torch.set_num_threads(threads)


def _dream_section(report: BenchReport, quick: bool) -> None:
    bench_dream(report, init_world_model(0), steps=20 if quick else 200, repeats=1 if quick else 3)


def bench_data(report: BenchReport, rollouts: int = 8, max_steps: int = 1000) -> None:
    """Collection frames/s with 1 and 2 workers and bytes per frame on disk."""
    section = "Rollout collection (Brownian policy, fast env, compressed .npz)"
    one = bench_collection(1, rollouts // 2, max_steps)
    two = bench_collection(2, rollouts, max_steps)
    report.add(section, "1 worker", one["frames_per_s"], "frames/s", f"{rollouts // 2} x {max_steps} steps")
    report.add(
        section,
        "2 workers",
        two["frames_per_s"],
        "frames/s",
        f"{two['frames_per_s'] / one['frames_per_s']:.2f}x 1 worker",
    )
    report.add(section, "size on disk", two["bytes_per_frame"], "bytes / frame", "64x64x3 raw: 12,288")


def bench_vae(report: BenchReport, batches: int = 20, memory_rollouts: tuple[int, int] = (20, 200)) -> None:
    """VAE training images/s through the data pipeline vs on random tensors; peak memory vs data-set size."""
    section = "VAE training (batch 100, CPU)"
    speed = bench_vae_training(batches=batches, device="cpu")
    report.add(section, "forward+backward on random tensors", speed["raw_images_per_s"], "images/s")
    report.add(section, "through the data pipeline", speed["pipeline_images_per_s"], "images/s")
    report.add(section, "data pipeline cost", 100 * speed["pipeline_overhead"], "%", "1 - pipeline / raw")
    with tempfile.TemporaryDirectory(prefix="sb3wm-bench-") as tmp:
        folders = []
        for count in memory_rollouts:
            folder = f"{tmp}/rollouts{count}"
            collect_rollouts(CollectConfig(folder, rollouts=count, workers=2, max_steps=50, progress=False))
            folders.append(folder)
        for result in bench_vae_memory(folders):
            report.add(
                section,
                f"peak memory of train-vae, {result['rollouts']} rollouts of 50 steps",
                result["peak_rss_mb"],
                "MB",
                f"{result['frames']:,} frames, 1 epoch",
            )


def _data_section(report: BenchReport, quick: bool) -> None:
    bench_data(report, rollouts=2 if quick else 8, max_steps=50 if quick else 1000)


def _vae_section(report: BenchReport, quick: bool) -> None:
    bench_vae(report, batches=2 if quick else 20, memory_rollouts=(2, 4) if quick else (20, 200))


# --- measurements -------------------------------------------------------------------------------------------
def bench_env_steps(fast: bool, steps: int = 500, seed: int = 0) -> float:
    """
    Measure environment steps per second (one process, random actions, resets on episode end).

    :param fast: benchmark :class:`FastCarRacing` (via :func:`make_car_racing`) rather than stock CarRacing-v3.
    :param steps: number of timed ``env.step`` calls (resets in between are timed too).
    :param seed: seed for the track and the actions.
    :return: steps per second.
    """
    env = make_car_racing(fast=fast)
    try:
        env.reset(seed=seed)
        env.action_space.seed(seed)
        start = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
        elapsed = time.perf_counter() - start
    finally:
        env.close()
    return steps / elapsed


def bench_collection(workers: int, rollouts: int, max_steps: int, stock_env: bool = False) -> dict[str, float]:
    """
    Collect Brownian rollouts into a temporary folder and measure them.

    :param workers: worker processes
    :param rollouts: number of rollouts
    :param max_steps: steps per rollout
    :param stock_env: stock CarRacing-v3 instead of the fast one
    :return: ``frames_per_s`` (worker start-up included), ``bytes_per_frame`` on disk, ``seconds``, ``frames``
    """
    with tempfile.TemporaryDirectory(prefix="sb3wm-bench-collect-") as tmp:
        summary = collect_rollouts(
            CollectConfig(
                out=tmp,
                rollouts=rollouts,
                workers=workers,
                max_steps=max_steps,
                stock_env=stock_env,
                progress=False,
            )
        )
    return {
        "workers": float(summary.workers),
        "frames": float(summary.frames),
        "seconds": summary.seconds,
        "frames_per_s": summary.frames_per_s,
        "bytes_per_frame": summary.bytes_per_frame,
    }


def _vae_step(model: ConvVAE, optimizer: torch.optim.Optimizer, x: torch.Tensor) -> None:
    mu, logvar = model.encode(x)
    loss = vae_loss(model.decode(model.reparameterize(mu, logvar)), x, mu, logvar)[0]
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    loss.item()


def bench_vae_training(
    data_dir: str | os.PathLike | None = None,
    batches: int = 30,
    batch_size: int = 100,
    device: str = "auto",
    warmup: int = 3,
) -> dict[str, float]:
    """
    VAE training images/s through the data pipeline (:class:`~sb3_worldmodel.data.FrameDataset` over a
    rollout folder) against the same model's forward+backward+step on random tensors already in memory.

    :param data_dir: a rollout folder; None: collect 8 Brownian rollouts of 150 steps into a temporary one
    :param batches: timed batches of each kind
    :param batch_size: frames per batch
    :param device: torch device
    :param warmup: untimed batches first
    :return: ``raw_images_per_s``, ``pipeline_images_per_s``, ``loader_images_per_s`` (loading alone),
        ``pipeline_overhead`` (1 - pipeline / raw)
    """
    resolved = resolve_device(device)
    with tempfile.TemporaryDirectory(prefix="sb3wm-bench-vae-") as tmp:
        if data_dir is None:
            data_dir = Path(tmp) / "rollouts"
            collect_rollouts(CollectConfig(str(data_dir), rollouts=8, workers=1, max_steps=150, progress=False))
        refs, _ = open_rollout_dirs(data_dir)
        needed = (batches + warmup) * batch_size
        dataset = FrameDataset(refs, batch_size, max_frames=needed)
        if dataset.num_frames() < needed:
            raise UserError(f"bench: '{data_dir}' holds {dataset.num_frames()} frames, {needed} needed")

        def sync() -> None:
            if resolved.type == "cuda":
                torch.cuda.synchronize()

        torch.manual_seed(0)
        model = ConvVAE().to(resolved).train()
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
        random_frames = np.random.default_rng(0).integers(0, 256, (batch_size, 64, 64, 3), dtype=np.uint8)
        for _ in range(warmup):
            _vae_step(model, optimizer, frames_to_tensor(random_frames, resolved))
        sync()
        start = time.perf_counter()
        for _ in range(batches):
            _vae_step(model, optimizer, frames_to_tensor(random_frames, resolved))
        sync()
        raw = batches * batch_size / (time.perf_counter() - start)

        start, seen = time.perf_counter(), 0
        for frames in dataset.batches(1):
            seen += len(frames)
        loader = seen / (time.perf_counter() - start)

        seen = 0
        for index, frames in enumerate(dataset.batches(2)):
            if index == warmup:
                sync()
                start, seen = time.perf_counter(), 0
            _vae_step(model, optimizer, frames_to_tensor(frames, resolved))
            seen += len(frames)
        sync()
        pipeline = seen / (time.perf_counter() - start)
    return {
        "device": str(resolved),
        "raw_images_per_s": raw,
        "pipeline_images_per_s": pipeline,
        "loader_images_per_s": loader,
        "pipeline_overhead": 1 - pipeline / raw,
    }


def peak_rss_of_command(argv: Sequence[str]) -> tuple[int, float]:
    """
    Run a command and measure it.

    :return: its peak resident memory in bytes (``ru_maxrss`` of the process, Linux) and its wall time in s
    :raises RuntimeError: the command failed
    """
    start = time.perf_counter()
    process = subprocess.Popen(list(argv), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(process.pid, 0)
    process.returncode = os.waitstatus_to_exitcode(status)
    stderr = process.stderr.read().decode(errors="replace") if process.stderr else ""
    if process.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({process.returncode}): {stderr[-2000:]}")
    return usage.ru_maxrss * 1024, time.perf_counter() - start


def bench_vae_memory(
    data_dirs: Sequence[str | os.PathLike], epochs: int = 1, batch_size: int = 100, device: str = "cpu"
) -> list[dict[str, float]]:
    """
    Peak memory of ``sb3-wm train-vae`` (a subprocess each) on each rollout folder: flat when the data
    pipeline streams.

    :return: per folder: ``rollouts``, ``frames``, ``peak_rss_mb``, ``seconds``
    """
    results = []
    with tempfile.TemporaryDirectory(prefix="sb3wm-bench-mem-") as tmp:
        for i, data_dir in enumerate(data_dirs):
            refs, _ = open_rollout_dirs(data_dir)
            argv = [
                sys.executable,
                "-m",
                "sb3_worldmodel.cli",
                "train-vae",
                "--data",
                str(data_dir),
                "--out",
                str(Path(tmp) / f"vae{i}.pt"),
                "--epochs",
                str(epochs),
                "--batch-size",
                str(batch_size),
                "--device",
                device,
                "--no-progress",
            ]
            rss, seconds = peak_rss_of_command(argv)
            results.append(
                {
                    "rollouts": len(refs),
                    "frames": sum(r.length + 1 for r in refs),
                    "peak_rss_mb": rss / 2**20,
                    "seconds": seconds,
                }
            )
    return results


def bench_train(
    report: BenchReport, n_envs: int = 8, timesteps: int = 8192, gradient_steps: int = 200, quick: bool = False
) -> None:
    """
    SB3 training speed on [z, h] against the env plus world model alone, at equal n_envs (raw-frame envs in a
    SubprocVecEnv, one batched VecWorldModel encode per step, as ``sb3-wm train`` runs them): PPO's training
    steps/s with the paper's and the tuned settings (collection and updates over about ``timesteps`` steps;
    model selection left out), and the off-policy algorithms' ms per gradient step at batch 32 and 256.
    """
    import dataclasses

    from sb3_worldmodel.agents.registry import load_config
    from sb3_worldmodel.agents.sb3 import build_model, make_training_env

    section = f"SB3 training on [z, h], {n_envs} envs ({os.cpu_count()} cores)"
    with tempfile.TemporaryDirectory() as tmp:
        wm_path = Path(tmp) / "world_model.pt"
        init_world_model(0).save(wm_path)
        vec_env = "dummy" if quick else "subproc"  # quick: no worker start-up
        env = make_training_env(load_config("ppo", None, n_envs=n_envs, vec_env=vec_env), wm_path, 0)
        try:
            steps = 50 if quick else 500
            rng = np.random.default_rng(0)
            low, high = env.action_space.low, env.action_space.high

            def random_steps() -> int:
                env.reset()
                for _ in range(steps):
                    env.step(rng.uniform(low, high, size=(n_envs, len(low))).astype(np.float32))
                return steps * n_envs

            env_rate = _best_rate(random_steps, 1 if quick else 2)
            report.add(section, "env + world model (random actions)", env_rate, "steps/s", "the ceiling")
            ppo_runs = (
                ("PPO, the paper's settings", None, True),
                ("PPO, the paper's settings, fused_adam false", None, False),
                ("PPO, ppo_best", "ppo_best", True),
            )
            for label, name, fused in ppo_runs:
                config = load_config("ppo", name, n_envs=n_envs, fused_adam=fused)
                # the env above has no reward normaliser; quick runs take one short rollout
                config = dataclasses.replace(config, normalize_reward=False, **({"n_steps": 16} if quick else {}))
                per_update = config.n_steps * n_envs
                if per_update % config.batch_size:
                    config = dataclasses.replace(config, batch_size=per_update)
                model = build_model("ppo", config, env, False, 0, "cpu", None)
                start = time.perf_counter()
                model.learn(per_update if quick else max(per_update, timesteps))
                rate = model.num_timesteps / (time.perf_counter() - start)
                report.add(section, label, rate, "steps/s", f"{rate / env_rate:.0%} of the env + world model")
        finally:
            env.close()
        env = make_training_env(load_config("ppo", None, n_envs=1, vec_env="dummy"), wm_path, 0)
        try:
            for batch in OFF_POLICY_BATCHES:
                _bench_gradient_steps(report, env, batch, 5 if quick else gradient_steps, 30 if quick else 300)
        finally:
            env.close()


OFF_POLICY_BATCHES = (32, 256)
"""The minibatches of the off-policy gradient-step timings: the paper's DDPG (32) and SB3's default (256)."""


def _bench_gradient_steps(report: BenchReport, env, batch: int, count: int, filled: int) -> None:
    """
    ms per gradient step of each off-policy algorithm at minibatch ``batch`` on [z, h], with the levers that leave
    the algorithm as it is (fused Adam, torch threads, the critic's size), and the replay sample's share of a step.
    """
    import dataclasses

    import torch

    from sb3_worldmodel.agents.registry import load_config
    from sb3_worldmodel.agents.sb3 import build_model

    section = f"Off-policy gradient steps on [z, h] (batch {batch}, 1 env, torch threads {torch.get_num_threads()})"
    threads = torch.get_num_threads()
    for label, algo, settings, use_threads in (
        ("DDPG, the paper's networks", "ddpg", {}, threads),
        ("DDPG, the paper's networks, fused_adam false", "ddpg", {"fused_adam": False}, threads),
        ("DDPG, the paper's networks, 1 torch thread", "ddpg", {}, 1),
        ("DDPG, ddpg_best's networks (critic 256, 256)", "ddpg", "ddpg_best", threads),
        ("SAC", "sac", {}, threads),
        ("TQC", "tqc", {}, threads),
        ("CrossQ (critics 1024, 1024)", "crossq", {}, threads),
        ("CrossQ, qf_arch [256, 256] (SAC's critics)", "crossq", {"qf_arch": [256, 256]}, threads),
    ):
        config = load_config(algo, settings, n_envs=1, vec_env="dummy", batch_size=batch, learning_starts=filled)
        config = dataclasses.replace(config, buffer_size=2_000)
        model = build_model(algo, config, env, False, 0, "cpu", None)
        model.learn(filled)  # random actions into the buffer; learning starts after them
        torch.set_num_threads(use_threads)
        try:
            start = time.perf_counter()
            model.train(gradient_steps=count, batch_size=batch)
            ms = 1000 * (time.perf_counter() - start) / count
            start = time.perf_counter()
            for _ in range(count):
                model.replay_buffer.sample(batch)
            sample_ms = 1000 * (time.perf_counter() - start) / count
        finally:
            torch.set_num_threads(threads)
        note = f"{1000 / ms:.0f} gradient steps/s; replay sample {sample_ms / ms:.0%} of it"
        report.add(section, label, ms, "ms / gradient step", note)


def bench_cmaes(
    report: BenchReport, popsize: int = 16, max_steps: int = 300, batches: Sequence[int] = (1, 4, 8, 16)
) -> None:
    """
    CMA-ES training speed per core: one generation of ``popsize`` candidates (random controllers near W = 0) on one
    track, ``max_steps``-step episodes, in this process on one torch thread, as one worker plays its share, with
    the candidates played one at a time or ``batch`` at a time in lock-step (:mod:`sb3_worldmodel.agents.lockstep`).
    """
    from sb3_worldmodel.agents.controller import LinearController
    from sb3_worldmodel.agents.episodes import AgentSpec, EpisodeRunner

    section = f"CMA-ES generation of {popsize} candidates, one core ({max_steps}-step episodes)"
    params = np.random.default_rng(0).normal(0, 0.1, (popsize, LinearController.n_params()))
    with tempfile.TemporaryDirectory() as tmp:
        wm_path = Path(tmp) / "world_model.pt"
        init_world_model(0).save(wm_path)
        base = None
        for batch in batches:
            spec = AgentSpec(world_model=str(wm_path), max_episode_steps=max_steps, batch_episodes=batch)
            with EpisodeRunner(spec) as runner:
                runner.run([TRAIN_BENCH_SEED], params=params[:1])  # warm-up: envs built, track code loaded

                def generation(runner=runner) -> int:
                    return int(runner.run([TRAIN_BENCH_SEED], params=params)[1].sum())

                rate = _best_rate(generation, 2)
            base = base or rate
            label = "one at a time" if batch == 1 else f"{batch} in lock-step"
            report.add(section, label, rate, "env steps/s", f"{rate / base:.2f}x one at a time")
    bench_interleaved_envs(report, max(batches), steps=max(20, max_steps // 3))


def bench_interleaved_envs(report: BenchReport, count: int, steps: int = 100) -> None:
    """
    Fast-env step time with ``count`` envs stepped in turn (as a lock-step worker steps them) against one env:
    what the render surfaces shared by a thread's envs keep in cache.
    """
    from sb3_worldmodel.envs.factory import make_raw_env

    section = f"Fast CarRacing, {count} envs stepped in turn on one core"
    action = np.array([0.0, 0.5, 0.0], dtype=np.float32)
    per_step = {}
    for n in (1, count):
        envs = [make_raw_env() for _ in range(n)]
        for i, env in enumerate(envs):
            env.reset(seed=TRAIN_BENCH_SEED + i)

        def steps_in_turn(envs=envs) -> int:
            for _ in range(steps):
                for env in envs:
                    env.step(action)
            return steps * len(envs)

        steps_in_turn()  # past the zoom-in of the first frames
        per_step[n] = 1000 / _best_rate(steps_in_turn, 3)
        for env in envs:
            env.close()
    report.add(section, "1 env", per_step[1], "ms / step", "")
    report.add(section, f"{count} envs in turn", per_step[count], "ms / step", f"{per_step[count] / per_step[1]:.2f}x")


TRAIN_BENCH_SEED = 2_000_000


def _train_section(report: BenchReport, quick: bool) -> None:
    bench_train(report, n_envs=2 if quick else 8, quick=quick)


def _cmaes_section(report: BenchReport, quick: bool) -> None:
    if quick:
        bench_cmaes(report, popsize=4, max_steps=20, batches=(1, 4))
    else:
        bench_cmaes(report)


SECTIONS: dict[str, Callable[[BenchReport, bool], None]] = {
    "env": _env_section,
    "world-model": _world_model_section,
    "collect": _data_section,
    "vae": _vae_section,
    "dream": _dream_section,
    "train": _train_section,
    "cmaes": _cmaes_section,
}
