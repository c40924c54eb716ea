"""`sb3-wm bench`: speed measured as ratios from one run (never asserted in tests)."""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from sb3_worldmodel.world_model import WorldModel, init_world_model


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
    from sb3_worldmodel.envs import bench_env_steps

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


def bench_data(report: BenchReport, rollouts: int = 8, max_steps: int = 1000) -> None:
    """Collection frames/s with 1 and 2 workers and bytes per frame on disk."""
    from sb3_worldmodel.data import bench_collection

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
    import tempfile

    from sb3_worldmodel.data import CollectConfig, collect_rollouts
    from sb3_worldmodel.vae import bench_vae_memory, bench_vae_training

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


SECTIONS: dict[str, Callable[[BenchReport, bool], None]] = {
    "env": _env_section,
    "world-model": _world_model_section,
    "collect": _data_section,
    "vae": _vae_section,
}
