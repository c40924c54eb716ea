"""`sb3-wm curves`: learning curves and steps-to-score, read from real agent folders."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys

import pytest

from sb3_worldmodel.agents import train_agent
from sb3_worldmodel.cli import main
from sb3_worldmodel.curves import plot_learning_curves, read_learning_curve

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def agents(wm_path, tmp_path_factory):
    root = tmp_path_factory.mktemp("curves")
    config = {"max_episode_steps": 20, "eval_episodes": 1, "eval_every": 40, "vec_env": "dummy", "n_envs": 2}
    config.update(n_steps=20, batch_size=20)
    train_agent("ppo", root / "ppo", wm_path, config=config, timesteps=120, device="cpu", progress_bar=False)
    repeat = {**config, "action_repeat": 2}
    train_agent("ppo", root / "repeat2", wm_path, config=repeat, timesteps=40, device="cpu", progress_bar=False)
    cmaes = {"max_episode_steps": 20, "eval_episodes": 1, "eval_every": 1, "popsize": 4, "generations": 2}
    train_agent("cmaes", root / "cmaes", wm_path, config=cmaes, workers=0, progress_bar=False)
    return root


def test_curves_read_the_selection_checks_and_find_the_first_reaching(agents):
    curve = read_learning_curve(agents / "ppo")
    with open(agents / "ppo" / "selection.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    assert curve.unit == "env steps" and list(curve.steps) == [int(row["timesteps"]) for row in rows] == [40, 80, 120]
    assert list(curve.selection_mean) == pytest.approx([float(row["mean"]) for row in rows])
    assert curve.train_returns.size == curve.train_steps.size > 0
    best = curve.selection_mean.max()
    first = int(curve.steps[list(curve.selection_mean).index(best)])
    assert curve.first_reaching(best) == first and curve.first_reaching(best + 1) is None
    cmaes = read_learning_curve(agents / "cmaes")
    with open(agents / "cmaes" / "generations.csv", newline="") as file:
        generations = list(csv.DictReader(file))
    assert cmaes.unit == "env steps" and list(cmaes.train_steps) == [int(row["env_steps"]) for row in generations]
    assert list(cmaes.steps) == list(cmaes.train_steps) and 4 <= cmaes.steps[0] < cmaes.steps[1] <= 2 * 4 * 20
    frames = json.loads((agents / "cmaes" / "agent.json").read_text())["env_frames"]
    assert 2 <= frames - cmaes.steps[1] <= 2 * 20  # what is left: the two selection episodes


def test_an_agent_holding_each_action_for_two_frames_counts_decisions_not_env_steps(agents, tmp_path):
    curve = read_learning_curve(agents / "repeat2")
    assert curve.unit == "decisions (2 frames each)" and list(curve.steps) == [40]
    # its own panel beside the env steps one: the two x axes count different things
    plot_learning_curves([curve, read_learning_curve(agents / "ppo")], tmp_path / "two.png")
    assert (tmp_path / "two.png").stat().st_size > 0


def test_plot_and_cli_summary(agents, tmp_path, capsys):
    curves = [read_learning_curve(agents / name) for name in ("ppo", "cmaes")]
    path = plot_learning_curves(curves, tmp_path / "curves.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    main(
        ["curves", str(agents / "ppo"), str(agents / "cmaes"), "--threshold", "-1000", "--out", str(tmp_path / "c.png")]
    )
    out = capsys.readouterr().out
    assert "ppo (PPO): best selection mean" in out and ">= -1000: first at 40 env steps" in out
    assert "cmaes (CMA-ES)" in out and f"first at {int(curves[1].steps[0]):,} env steps" in out
    with pytest.raises(SystemExit) as exit_info:
        main(["curves", str(tmp_path)])
    assert exit_info.value.code == 2


def test_a_reader_that_goes_away_ends_the_command_quietly(agents):
    read_end, write_end = os.pipe()
    os.close(read_end)  # as `sb3-wm curves ... | head -1` once head has its line
    try:
        command = [sys.executable, "-m", "sb3_worldmodel.cli", "curves", str(agents / "ppo")]
        done = subprocess.run(command, stdout=write_end, stderr=subprocess.PIPE, timeout=120)
    finally:
        os.close(write_end)
    assert done.returncode == 128 + signal.SIGPIPE and done.stderr == b""
