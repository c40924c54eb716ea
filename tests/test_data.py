"""Rollout collection (real CarRacing-v3, worker processes), the storage format and the streaming datasets."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sb3_worldmodel.cli import main
from sb3_worldmodel.data import (
    BROWNIAN_SIGMA,
    BrownianPolicy,
    CollectConfig,
    CorruptRolloutWarning,
    FrameDataset,
    Rollout,
    RolloutRef,
    RolloutWorkerError,
    SequenceDataset,
    collect_rollouts,
    open_rollout_dirs,
    read_manifest,
    rollout_name,
    save_series,
    split_rollouts,
)
from sb3_worldmodel.data.preprocessing import Preprocessing
from sb3_worldmodel.data.rollouts import SkipLog
from sb3_worldmodel.envs import make_car_racing

STEPS = 50


@pytest.fixture(scope="module")
def rollout_dir(tmp_path_factory) -> Path:
    """3 Brownian rollouts of 50 steps, collected by `sb3-wm collect` with 2 worker processes."""
    out = tmp_path_factory.mktemp("collect") / "rollouts"
    main(
        ["collect", "--out", str(out), "--rollouts", "3", "--workers", "2", "--max-steps", str(STEPS), "--no-progress"]
    )
    return out


def test_collect_writes_rollouts_manifest_and_meta(rollout_dir):
    files = sorted(p.name for p in rollout_dir.glob("rollout_*.npz"))
    assert files == [rollout_name(i) for i in range(3)]
    manifest = read_manifest(rollout_dir)
    for seed in range(3):
        rollout = Rollout.load(rollout_dir / rollout_name(seed))
        assert rollout.seed == seed
        assert rollout.frames.shape == (STEPS + 1, 64, 64, 3) and rollout.frames.dtype == np.uint8
        assert rollout.actions.shape == (STEPS, 3) and rollout.actions.dtype == np.float32
        assert rollout.rewards.shape == (STEPS,) and rollout.rewards.dtype == np.float32
        assert rollout.terminated.dtype == rollout.truncated.dtype == np.bool_
        assert rollout.truncated[-1] and not rollout.truncated[:-1].any()
        low, high = np.array([-1, 0, 0]), np.array([1, 1, 1])
        assert ((rollout.actions >= low) & (rollout.actions <= high)).all()
        entry = manifest[rollout_name(seed)]
        assert entry["seed"] == seed and entry["length"] == STEPS and entry["policy"] == "brownian"
        assert entry["return"] == pytest.approx(float(rollout.rewards.sum()), abs=1e-3)
    meta = json.loads((rollout_dir / "meta.json").read_text())
    assert meta["preprocessing"] == dataclasses.asdict(Preprocessing())
    assert meta["noise"] == pytest.approx(BROWNIAN_SIGMA) and meta["max_steps"] == STEPS
    # The frame after reset, resized by the world model's own preprocessing.
    env = make_car_racing()
    first, _ = env.reset(seed=1)
    env.close()
    np.testing.assert_array_equal(Rollout.load(rollout_dir / rollout_name(1)).frames[0], Preprocessing()(first))


def test_rollouts_do_not_depend_on_the_number_of_workers(rollout_dir, tmp_path):
    collect_rollouts(CollectConfig(str(tmp_path), rollouts=1, workers=1, max_steps=STEPS, seed=2, progress=False))
    alone, pooled = Rollout.load(tmp_path / rollout_name(2)), Rollout.load(rollout_dir / rollout_name(2))
    for field in ("frames", "actions", "rewards", "terminated", "truncated"):
        np.testing.assert_array_equal(getattr(alone, field), getattr(pooled, field))


def test_rerun_skips_rollouts_on_disk(rollout_dir):
    mtimes = {p: p.stat().st_mtime_ns for p in rollout_dir.glob("rollout_*.npz")}
    summary = collect_rollouts(CollectConfig(str(rollout_dir), rollouts=3, workers=2, max_steps=STEPS, progress=False))
    assert (summary.collected, summary.skipped) == (0, 3)
    assert {p: p.stat().st_mtime_ns for p in rollout_dir.glob("rollout_*.npz")} == mtimes


def test_rerun_sorts_a_manifest_left_in_completion_order(rollout_dir, tmp_path):
    # Workers finish in any order; a run killed after its last rollout but before the sorted rewrite leaves
    # the manifest in completion order. The rerun has nothing to collect and still leaves it in seed order.
    data = tmp_path / "rollouts"
    shutil.copytree(rollout_dir, data)
    manifest = data / "manifest.jsonl"
    reference = manifest.read_text()
    manifest.write_text("".join(reversed(reference.splitlines(keepends=True))))
    summary = collect_rollouts(CollectConfig(str(data), rollouts=3, workers=2, max_steps=STEPS, progress=False))
    assert summary.collected == 0
    assert manifest.read_text() == reference


def test_resume_with_other_settings_is_refused(rollout_dir, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["collect", "--out", str(rollout_dir), "--rollouts", "3", "--max-steps", "60"])
    assert exit_info.value.code == 2
    assert f"was collected with max_steps {STEPS}, this run asks for 60" in capsys.readouterr().err


def test_brownian_policy_walks_inside_the_box():
    import gymnasium as gym

    space = gym.spaces.Box(np.array([-1, 0, 0], np.float32), np.array([1, 1, 1], np.float32))
    policy = BrownianPolicy(space, seed=3)
    walk = np.stack([policy() for _ in range(2000)])
    assert ((walk >= space.low) & (walk <= space.high)).all()
    policy = BrownianPolicy(space, seed=3)
    np.testing.assert_array_equal(walk[:10], np.stack([policy() for _ in range(10)]))
    steps = np.diff(walk[:, 0])
    inside = np.abs(walk[1:, 0]) < 0.9  # clipping shortens steps at the bounds
    assert np.std(steps[inside]) == pytest.approx(BROWNIAN_SIGMA, rel=0.15)


def test_truncated_file_is_skipped_with_its_name(rollout_dir, tmp_path):
    data = tmp_path / "rollouts"
    shutil.copytree(rollout_dir, data)
    broken = data / rollout_name(1)
    broken.write_bytes(broken.read_bytes()[: broken.stat().st_size // 2])
    skip_log = SkipLog()
    with pytest.warns(CorruptRolloutWarning, match=broken.name):
        refs, _ = open_rollout_dirs(data, skip_log)  # every file's array headers are read on opening
    assert broken not in [ref.path for ref in refs]
    dataset = FrameDataset(refs, batch_size=16, chunk_rollouts=2, skip_log=skip_log)
    frames = sum(len(batch) for batch in dataset.batches(0))
    assert frames == 2 * (STEPS + 1)
    assert len(dataset.skip_log) == 1 and broken.name in dataset.skip_log.summary()
    # Collecting again replaces it.
    with pytest.warns(CorruptRolloutWarning, match=broken.name):
        summary = collect_rollouts(CollectConfig(str(data), rollouts=3, workers=1, max_steps=STEPS, progress=False))
    assert (summary.collected, summary.skipped) == (1, 2)
    assert Rollout.load(broken).length == STEPS


def test_killed_collect_leaves_no_partial_file(tmp_path):
    out = tmp_path / "rollouts"
    command = [sys.executable, "-m", "sb3_worldmodel.cli", "collect", "--out", str(out), "--rollouts", "3"]
    command += ["--workers", "1", "--max-steps", "150", "--no-progress"]
    process = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while not (out / rollout_name(0)).exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    written = list(out.glob("rollout_*.npz"))
    assert 1 <= len(written) < 3, "the run should be killed after its first rollout"
    for path in written:
        assert Rollout.load(path).length == 150
    (out / f".{rollout_name(2)}.deadbeef.tmp").write_bytes(b"partial")  # as a kill mid-write leaves it
    summary = collect_rollouts(CollectConfig(str(out), rollouts=3, workers=1, max_steps=150, progress=False))
    assert summary.collected + summary.skipped == 3 and summary.collected >= 1
    assert sorted(p.name for p in out.glob("rollout_*.npz")) == [rollout_name(i) for i in range(3)]
    assert not list(out.glob(".*.tmp"))
    assert len(read_manifest(out)) == 3


def test_worker_error_names_the_rollout(tmp_path):
    broken = Preprocessing()
    broken.interpolation = "cubic"  # only a worker builds its Preprocessing from this: it fails there
    config = CollectConfig(str(tmp_path), rollouts=2, workers=2, max_steps=5, preprocessing=broken, progress=False)
    with pytest.raises(RolloutWorkerError, match=r"rollout \d \(seed \d\) failed in a worker") as error:
        collect_rollouts(config)
    assert "cubic" in str(error.value)
    assert not list(tmp_path.glob("rollout_*.npz"))


def test_frame_dataset_visits_every_frame_once_per_epoch(rollout_dir):
    refs, preprocessing = open_rollout_dirs(rollout_dir)
    assert preprocessing == Preprocessing() and [r.length for r in refs] == [STEPS] * 3
    expected = np.concatenate([Rollout.load(r.path).frames for r in refs])
    dataset = FrameDataset(refs, batch_size=32, chunk_rollouts=2, seed=1)
    batches = list(dataset.batches(0))
    assert [len(b) for b in batches[:-1]] == [32] * (len(batches) - 1) and len(batches) == len(dataset)
    frames = np.concatenate(batches)
    assert len(frames) == len(expected) == dataset.num_frames()
    key = lambda f: f.reshape(len(f), -1).sum(axis=1, dtype=np.int64)  # noqa: E731
    np.testing.assert_array_equal(np.sort(key(frames)), np.sort(key(expected)))
    assert not np.array_equal(frames, expected), "frames should be shuffled"
    np.testing.assert_array_equal(np.concatenate(list(dataset.batches(0))), frames)  # same epoch, same order
    capped = FrameDataset(refs, batch_size=32, max_frames=70)
    assert sum(len(b) for b in capped.batches(3)) == 70
    ordered = np.concatenate(list(FrameDataset(refs, 40, shuffle=False, prefetch=False).batches(0)))
    np.testing.assert_array_equal(ordered, expected)


def test_split_holds_out_whole_rollouts_stably(tmp_path):
    refs = [RolloutRef(tmp_path / "d" / rollout_name(i), 10) for i in range(200)]
    train, val = split_rollouts(refs, 0.1)
    assert {r.path for r in train}.isdisjoint({r.path for r in val}) and len(train) + len(val) == 200
    assert 8 <= len(val) <= 35
    train2, val2 = split_rollouts(refs[:150], 0.1)
    assert {r.path for r in val2} == {r.path for r in val if r in refs[:150]}
    assert len(split_rollouts(refs[:2], 0.05)[1]) == 1


def test_sequences_never_cross_rollout_boundaries(tmp_path):
    lengths = [10, 33, 70, 64, 7]
    refs = []
    for index, length in enumerate(lengths):
        t = np.arange(length + 1, dtype=np.float32)
        mu = np.stack([t, np.full_like(t, index)], axis=1)
        path = tmp_path / rollout_name(index)
        save_series(
            path,
            mu=mu,
            logvar=-mu,
            actions=np.repeat(t[:-1, None], 3, axis=1),
            rewards=t[:-1] * 10,
            terminated=np.arange(length) == length - 1,
        )
        refs.append(RolloutRef(path, length))
    seq_len = 8
    dataset = SequenceDataset(refs, seq_len, batch_size=5, chunk_rollouts=2, seed=0)
    covered = set()
    for epoch in range(6):
        for batch in dataset.batches(epoch):
            assert batch["mu"].shape[1:] == (seq_len + 1, 2) and batch["actions"].shape[1:] == (seq_len, 3)
            for i, (rollout, start) in enumerate(zip(batch["rollout"], batch["start"], strict=True)):
                assert start >= 0 and start + seq_len <= lengths[rollout]
                np.testing.assert_array_equal(batch["mu"][i, :, 1], rollout)  # one rollout only
                np.testing.assert_array_equal(batch["mu"][i, :, 0], np.arange(start, start + seq_len + 1))
                np.testing.assert_array_equal(batch["actions"][i, :, 0], np.arange(start, start + seq_len))
                np.testing.assert_array_equal(
                    batch["dones"][i], (np.arange(start, start + seq_len) == lengths[rollout] - 1)
                )
                covered.update((int(rollout), t) for t in range(start, start + seq_len))
    assert not any(r == 4 for r, _ in covered), "a rollout shorter than L gives no sequence"
    assert len(covered) > 0.9 * sum(n for n in lengths if n >= seq_len), "random offsets cover the steps"
    val = SequenceDataset(refs, seq_len, batch_size=4, shuffle=False)
    assert sum(len(b["start"]) for b in val.batches(0)) == val.num_sequences() == 1 + 8 + 8 + 4


def test_bad_collect_input_is_one_line(tmp_path, capsys):
    for argv, needle in [
        (["--policy", str(tmp_path / "nope")], f"policy '{tmp_path / 'nope'}': neither 'brownian' nor an agent folder"),
        (["--noise", "-1"], "--noise"),
        (["--rollouts", "0"], "--rollouts"),
        (["--stochastic"], "--stochastic/--deterministic: tell an agent --policy how to act"),
    ]:
        args = ["collect", "--out", str(tmp_path / "out"), "--rollouts", "1"] + argv
        with pytest.raises(SystemExit) as exit_info:
            main(args)
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err


def test_collect_with_an_agent(tmp_path, wm_path):
    from sb3_worldmodel import agents
    from sb3_worldmodel.agents import LinearController
    from sb3_worldmodel.files import write_json

    agent_dir = tmp_path / "agent"
    agent_dir.mkdir()
    config = agents.CMAESConfig()
    write_json(agent_dir / agents.AGENT_FILE, agents.folder.new_agent_info("cmaes", agent_dir, config, 0, wm_path))
    rng = np.random.default_rng(0)
    LinearController(rng.normal(0, 0.1, (3, 288)), np.array([0.0, 1.0, 0.0])).save(
        agent_dir / agents.ALGORITHMS["cmaes"].model_files["best"]
    )
    out = tmp_path / "rollouts"
    summary = collect_rollouts(
        CollectConfig(str(out), rollouts=1, workers=1, policy=str(agent_dir), noise=0.1, max_steps=20, progress=False),
        load_policy=agents.load_agent,
    )
    assert summary.collected == 1
    rollout = Rollout.load(out / rollout_name(0))
    assert rollout.frames.shape == (21, 64, 64, 3) and rollout.actions.shape == (20, 3)
    assert read_manifest(out)[rollout_name(0)]["policy"] == str(agent_dir.resolve())
    # a folder collected before meta.json recorded how the agent acted (its mean action) still resumes
    meta = json.loads((out / "meta.json").read_text())
    assert meta.pop("deterministic") is True
    (out / "meta.json").write_text(json.dumps(meta))
    config = CollectConfig(str(out), rollouts=2, workers=1, policy=str(agent_dir), noise=0.1, max_steps=20)
    summary = collect_rollouts(dataclasses.replace(config, progress=False), load_policy=agents.load_agent)
    assert (summary.collected, summary.skipped) == (1, 1)
