"""
Injected faults: ``kill -9`` of ``sb3-wm`` at random points of collect, evaluate, train-vae, train-mdrnn,
train cmaes and a small pipeline, then the same command again. The final artefacts must equal an
uninterrupted run's, bit for bit (every array and tensor, every loss and return). And the workers of a killed
collect or evaluate must not outlive it.

Only the killed runs need a process of their own: the uninterrupted reference runs and the resumed ones run
``sb3_worldmodel.cli.main`` in the test process, on one torch thread like the killed ones (``OMP_NUM_THREADS=1``).

The kill points are drawn from a seeded generator (``SB3WM_FAULT_SEED``, default 11); each kill comes at a random
delay after a milestone of the run (its first rollout, epoch, generation or episode), so it lands mid-work.
``SB3WM_FAULT_LOG=FILE`` appends one JSON line per injected fault (the figures of docs/reliability.md).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from sb3_worldmodel import cli as sb3_wm

pytestmark = [
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc and uses kill -9"),
    pytest.mark.usefixtures("one_torch_thread"),
]

RNG = random.Random(int(os.environ.get("SB3WM_FAULT_SEED", "11")))
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "SDL_VIDEODRIVER": "dummy"}


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "sb3_worldmodel.cli", *map(str, args)]


def run(*args: str) -> None:
    """`sb3-wm ARGS` to the end, in this process (an error exits non-zero or raises, failing the test)."""
    with contextlib.redirect_stdout(io.StringIO()):
        sb3_wm.main([str(arg) for arg in args])


def descendants(pid: int) -> list[int]:
    """The processes below ``pid``: its children (spawned workers, or a forkserver) and theirs (forked workers)."""
    parents = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            parents[int(entry)] = int(stat.rsplit(")", 1)[1].split()[1])
    found, frontier = [], [pid]
    while frontier:
        below = [child for child, parent in parents.items() if parent in frontier]
        found += below
        frontier = below
    return found


def alive(pid: int) -> bool:
    """Running (a zombie waiting for a reaper is dead)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def wait_until(condition: Callable[[], bool], timeout: float, process: subprocess.Popen | None = None) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        if process is not None and process.poll() is not None:
            return False
        time.sleep(0.05)
    return False


def log_fault(record: dict) -> None:
    path = os.environ.get("SB3WM_FAULT_LOG")
    if path:
        with open(path, "a") as file:
            file.write(json.dumps(record) + "\n")


def kill_mid_run(
    args: list[str],
    milestone: Callable[[], bool],
    tool: str,
    max_delay: float = 1.0,
    workers: int = 0,
    outputs: tuple[Path, ...] = (),
) -> dict:
    """
    Start ``sb3-wm ARGS``, SIGKILL it a random delay after ``milestone()`` holds, and check that the kill landed
    before the run finished and that its worker processes (at least ``workers`` of them) are gone 5 s later. A run
    that finished before its kill proves nothing about resuming: its ``outputs`` are removed and it is started
    again with a quarter of the delay, up to 3 times, after which the test fails.
    """
    for attempt in range(3):
        record = _kill_once(args, milestone, tool, max_delay / 4**attempt, workers)
        if not record["finished_first"]:
            return {**record, "attempts": attempt + 1}
        for path in outputs:
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink(missing_ok=True)
    raise AssertionError(f"{tool}: finished before each of 3 kills; the kill never landed mid-run")


def _kill_once(args: list[str], milestone: Callable[[], bool], tool: str, max_delay: float, workers: int) -> dict:
    process = subprocess.Popen(cli(*args), env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen: set[int] = set()  # every child observed, since workers that finished their share may exit before the kill

    def watching(condition: Callable[[], bool]) -> Callable[[], bool]:
        def check() -> bool:
            seen.update(descendants(process.pid))
            return condition()

        return check

    reached = wait_until(watching(milestone), 120, process)
    delay = RNG.uniform(0, max_delay)
    wait_until(watching(lambda: False), delay, process)
    seen.update(descendants(process.pid))
    kids = sorted(seen)
    finished = process.poll() is not None
    assert finished or len(kids) >= workers, f"{tool}: expected {workers} worker processes, found {kids}"
    process.kill()
    process.wait()
    gone = wait_until(lambda: not any(map(alive, kids)), 5)
    left = [] if gone else [pid for pid in kids if alive(pid)]
    record = {"tool": tool, "milestone": reached, "delay_s": round(delay, 3), "finished_first": finished}
    record["workers_left_after_5s"] = len(left)
    assert not left, f"{tool}: workers {left} outlived their killed parent"
    return record


def arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as npz:
        return dict(npz)


def assert_same_arrays(a: Path, b: Path) -> None:
    left, right = arrays(a), arrays(b)
    assert left.keys() == right.keys(), a.name
    for key in left:
        assert np.array_equal(left[key], right[key]), f"{a.name}: {key}"


def tensors(value, prefix: str = "") -> dict[str, object]:
    """Every tensor and number of a checkpoint, by path, except wall-clock times."""
    found: dict[str, object] = {}
    if isinstance(value, dict):
        for key, item in value.items():
            if key not in ("seconds", "images_per_s", "sequences_per_s", "frames_per_s", "package_version"):
                found.update(tensors(item, f"{prefix}/{key}"))
    elif isinstance(value, (list, tuple)):
        for index, item in enumerate(value):
            found.update(tensors(item, f"{prefix}/{index}"))
    elif isinstance(value, torch.Tensor) or (isinstance(value, (int, float)) and not isinstance(value, bool)):
        found[prefix] = value
    return found


def assert_same_checkpoint(a: Path, b: Path) -> None:
    left = tensors(torch.load(a, weights_only=True))
    right = tensors(torch.load(b, weights_only=True))
    left = {k: v for k, v in left.items() if not k.endswith(("_per_s", "/seconds", "content_sha256"))}
    right = {k: v for k, v in right.items() if not k.endswith(("_per_s", "/seconds", "content_sha256"))}
    assert left.keys() == right.keys(), a.name
    for key, value in left.items():
        other = right[key]
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, other), f"{a.name}: {key}"
        else:
            assert value == other or (value != value and other != other), f"{a.name}: {key}: {value} != {other}"


def csv_without_times(path: Path) -> list[list[str]]:
    rows = [line.split(",") for line in path.read_text().splitlines()]
    keep = [i for i, name in enumerate(rows[0]) if name not in ("seconds",) and not name.endswith("_per_s")]
    return [[row[i] for i in keep] for row in rows]


@pytest.fixture(scope="module")
def reference(tmp_path_factory, one_torch_thread) -> dict[str, Path]:
    """Uninterrupted runs of every tool, each on the previous one's output."""
    root = tmp_path_factory.mktemp("reference")
    paths = {"root": root, "data": root / "data", "vae": root / "vae.pt", "wm": root / "wm.pt", "agent": root / "agent"}
    run(*COLLECT, "--out", paths["data"])
    run(*VAE, "--data", paths["data"], "--out", paths["vae"])
    run(*MDRNN, "--data", paths["data"], "--vae", paths["vae"], "--out", paths["wm"], "--cache-dir", root / "cache")
    run(*CMAES, "--wm", paths["wm"], "--out", paths["agent"])
    run(*EVALUATE, paths["agent"], "--out", root / "eval.json")
    return paths


COLLECT = ["collect", "--rollouts", "3", "--max-steps", "40", "--workers", "2", "--no-progress"]
VAE = ["train-vae", "--epochs", "2", "--batch-size", "32", "--device", "cpu", "--no-progress", "--no-tensorboard"]
MDRNN = ["train-mdrnn", "--epochs", "2", "--seq-len", "8", "--batch-size", "8", "--device", "cpu"]
MDRNN += ["--no-progress", "--no-tensorboard"]
CMAES = ["train", "cmaes", "--generations", "3", "--popsize", "4", "--eval-every", "1", "--eval-episodes", "1"]
CMAES += ["--max-steps", "20", "--workers", "0", "--no-progress"]
EVALUATE = ["evaluate", "--episodes", "4", "--max-steps", "30", "--workers", "2"]


def test_killed_collect_resumes_to_the_same_rollouts(reference, tmp_path):
    out = tmp_path / "data"
    started = lambda: any(out.glob("rollout_*.npz"))  # noqa: E731
    record = kill_mid_run([*COLLECT, "--out", out], started, "collect", workers=2, outputs=(out,))
    run(*COLLECT, "--out", out)
    names = sorted(p.name for p in reference["data"].glob("rollout_*.npz"))
    assert sorted(p.name for p in out.glob("rollout_*.npz")) == names
    for name in names:
        assert_same_arrays(reference["data"] / name, out / name)
    assert (out / "manifest.jsonl").read_text() == (reference["data"] / "manifest.jsonl").read_text()
    assert not list(out.glob(".*.tmp"))
    log_fault({**record, "same_as_uninterrupted": True})


def test_killed_train_vae_resumes_bit_for_bit(reference, tmp_path):
    out = tmp_path / "vae.pt"
    last = tmp_path / "vae.last.pt"
    outputs = (out, last, tmp_path / "vae.csv")
    record = kill_mid_run([*VAE, "--data", reference["data"], "--out", out], last.exists, "train-vae", outputs=outputs)
    run(*VAE, "--data", reference["data"], "--out", out)
    assert_same_checkpoint(reference["vae"], out)
    assert_same_checkpoint(reference["root"] / "vae.last.pt", last)
    assert csv_without_times(tmp_path / "vae.csv") == csv_without_times(reference["root"] / "vae.csv")
    log_fault({**record, "same_as_uninterrupted": True})


def test_killed_train_mdrnn_resumes_bit_for_bit(reference, tmp_path):
    out = tmp_path / "wm.pt"
    last = tmp_path / "wm.last.pt"
    args = [*MDRNN, "--data", reference["data"], "--vae", reference["vae"], "--out", out]
    args += ["--cache-dir", tmp_path / "cache"]
    milestone = lambda: last.exists() or any((tmp_path / "cache").rglob("rollout_*.npz"))  # noqa: E731
    record = kill_mid_run(args, milestone, "train-mdrnn", outputs=(out, last, tmp_path / "cache"))
    run(*args)
    assert_same_checkpoint(reference["wm"], out)
    assert_same_checkpoint(reference["root"] / "wm.last.pt", last)
    log_fault({**record, "same_as_uninterrupted": True})


def test_killed_train_cmaes_resumes_bit_for_bit(reference, tmp_path):
    out = tmp_path / "agent"
    args = [*CMAES, "--wm", reference["wm"], "--out", out]
    record = kill_mid_run(args, (out / "es_state.pkl").exists, "train cmaes", max_delay=2.0, outputs=(out,))
    run(*args)
    for name in ("controller.npz", "best_model.npz", "best_candidate.npz"):
        assert_same_arrays(reference["agent"] / name, out / name)
    for name in ("generations.csv", "selection.csv"):
        assert csv_without_times(out / name) == csv_without_times(reference["agent"] / name)
    assert json.loads((out / "agent.json").read_text())["status"] == "done"
    log_fault({**record, "same_as_uninterrupted": True})


def test_killed_evaluate_resumes_with_the_same_returns(reference, tmp_path):
    out = tmp_path / "eval.json"
    progress = tmp_path / "eval.progress.jsonl"

    def one_episode_done() -> bool:
        return progress.is_file() and len(progress.read_text().splitlines()) >= 2

    args = [*EVALUATE, reference["agent"], "--out", out]
    record = kill_mid_run(args, one_episode_done, "evaluate", 0.5, workers=2, outputs=(out, progress))
    run(*EVALUATE, reference["agent"], "--out", out)
    result, expected = json.loads(out.read_text()), json.loads((reference["root"] / "eval.json").read_text())
    assert (result["seeds"], result["returns"], result["lengths"]) == (
        expected["seeds"],
        expected["returns"],
        expected["lengths"],
    )
    assert not progress.exists()
    assert result["resumed_episodes"] >= 1  # the episodes played before the kill were read back, not played again
    log_fault({**record, "same_as_uninterrupted": True, "resumed_episodes": result["resumed_episodes"]})


@pytest.mark.parametrize("tool", ["collect", "evaluate"])
def test_workers_die_with_a_terminated_parent(reference, tmp_path, tool):
    """SIGTERM of the parent mid-run (the kill -9 tests above check SIGKILL): no worker is left after 5 s."""
    sig = signal.SIGTERM
    if tool == "collect":
        args = ["collect", "--out", tmp_path / "d", "--rollouts", "30", "--max-steps", "100", "--workers", "2"]
        args += ["--no-progress"]
        started = lambda: any((tmp_path / "d").glob("rollout_*.npz"))  # noqa: E731
    else:
        args = ["evaluate", reference["agent"], "--episodes", "30", "--max-steps", "100", "--workers", "2"]
        args += ["--out", tmp_path / "e.json"]
        started = lambda: len((tmp_path / "e.progress.jsonl").read_text().splitlines()) >= 2  # noqa: E731
    process = subprocess.Popen(cli(*args), env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        assert wait_until(lambda: _safe(started), 120, process), process.stderr.read().decode()[-2000:]
        workers = descendants(process.pid)
        assert len(workers) >= 2  # the pool's workers (and the resource tracker)
        process.send_signal(sig)
        process.wait(10)
        gone = wait_until(lambda: not any(map(alive, workers)), 5)
        assert gone, f"{[p for p in workers if alive(p)]} still running 5 s after their parent's {sig.name}"
        log_fault({"tool": f"{tool} parent {sig.name}", "workers": len(workers), "workers_left_after_5s": 0})
    finally:
        if process.poll() is None:
            process.kill()


def test_terminated_train_cmaes_unwinds_as_interrupted_without_finishing_its_generation(reference, tmp_path):
    """
    SIGTERM of `train cmaes --workers 2` while its pool plays a generation (a scheduler preempting the job): the run
    unwinds as an interrupted one and ends its workers instead of waiting for the generation's episodes (32
    candidates x 1000 steps, far more than the 10 s allowed), exits 143 with the hint to resume, and marks
    agent.json "interrupted".
    """
    out = tmp_path / "agent"
    args = ["train", "cmaes", "--wm", reference["wm"], "--out", out, "--generations", "2", "--popsize", "32"]
    args += ["--max-steps", "1000", "--eval-episodes", "1", "--workers", "2", "--no-progress"]
    process = subprocess.Popen(cli(*args), env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:

        def running() -> bool:
            info = json.loads((out / "agent.json").read_text())
            return info.get("status") == "running" and len(descendants(process.pid)) >= 4

        assert wait_until(lambda: _safe(running), 120, process), process.stderr.read().decode()[-2000:]
        wait_until(lambda: False, 1.0, process)  # the workers take their first episodes
        workers = descendants(process.pid)
        signalled = time.monotonic()
        process.send_signal(signal.SIGTERM)
        rc = process.wait(10)
        exit_s = time.monotonic() - signalled
        stderr = process.stderr.read().decode()
        assert rc == 128 + signal.SIGTERM, stderr[-2000:]
        assert stderr.strip().splitlines()[-1] == "sb3-wm train: terminated; run the same command again to resume"
        info = json.loads((out / "agent.json").read_text())
        assert (info["status"], info["error"]) == ("interrupted", "stopped by SIGTERM")
        assert not (out / "es_state.pkl").exists()  # generation 1 never finished
        gone = wait_until(lambda: not any(map(alive, workers)), 5)
        assert gone, f"{[p for p in workers if alive(p)]} still running 5 s after their parent's SIGTERM"
        record = {"tool": "train cmaes parent SIGTERM", "workers": len(workers), "exit_s": round(exit_s, 2)}
        log_fault({**record, "workers_left_after_5s": 0})
    finally:
        if process.poll() is None:
            process.kill()


def _safe(condition: Callable[[], bool]) -> bool:
    try:
        return condition()
    except OSError:
        return False


def test_killed_pipeline_resumes_to_the_same_results(tmp_path):
    settings = tmp_path / "tiny.yaml"
    settings.write_text(
        "workers: 1\nwm1_rollouts: 3\nrollout_max_steps: 20\neval_episodes: 2\neval_max_episode_steps: 15\n"
        "vae: {epochs: 1, batch_size: 16, val_fraction: 0.34, tensorboard: false}\n"
        "mdrnn: {epochs: 1, seq_len: 8, batch_size: 4, val_fraction: 0.34, tensorboard: false}\n"
        "agents:\n  cmaes: {generations: 2, popsize: 4, eval_every: 1, eval_episodes: 1, max_episode_steps: 15,"
        " workers: 0}\n"
    )
    args = ["pipeline", "--preset", "smoke", "--experiments", "2", "--config", settings, "--no-progress"]
    reference, resumed = tmp_path / "reference", tmp_path / "resumed"
    run(*args, "--out", reference)
    stages = resumed / "stages"
    two_stages = lambda: len(list(stages.glob("*.json"))) >= 2  # noqa: E731
    record = kill_mid_run([*args, "--out", resumed], two_stages, "pipeline", 3.0, outputs=(resumed,))
    run(*args, "--out", resumed)
    for path in sorted(reference.rglob("*.pt")):
        assert_same_checkpoint(path, resumed / path.relative_to(reference))
    evals = sorted(reference.rglob("eval.json"))
    assert evals
    for path in evals:
        a, b = json.loads(path.read_text()), json.loads((resumed / path.relative_to(reference)).read_text())
        assert (a["seeds"], a["returns"], a["lengths"]) == (b["seeds"], b["returns"], b["lengths"])
    rollouts = [p for p in sorted(reference.rglob("rollout_*.npz")) if not p.parent.name.startswith("latents-")]
    assert rollouts
    for path in rollouts:  # (the latent caches are named by their VAE file's hash, whose bytes name a temporary)
        assert_same_arrays(path, resumed / path.relative_to(reference))
    log_fault({**record, "same_as_uninterrupted": True})
