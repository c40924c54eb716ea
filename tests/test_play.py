"""`sb3-wm play`: the side-by-side episode video is the evaluation episode of that seed, as mp4 or GIF; the
trace is that episode frame by frame."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest
from PIL import Image

from sb3_worldmodel import agents
from sb3_worldmodel.agents import LinearController
from sb3_worldmodel.cli import main
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.evaluate import evaluate_agent
from sb3_worldmodel.files import write_json
from sb3_worldmodel.play import BAR, PANEL, TraceRow, longest_standstill, play

STEPS = 40


@pytest.fixture(scope="module")
def controller_dir(tmp_path_factory, wm_path):
    """An agent folder holding a linear controller on the untrained world model."""
    agent_dir = tmp_path_factory.mktemp("play") / "agent"
    agent_dir.mkdir()
    info = agents.folder.new_agent_info("cmaes", agent_dir, agents.CMAESConfig(), 0, wm_path)
    write_json(agent_dir / agents.AGENT_FILE, info)
    rng = np.random.default_rng(0)
    controller = LinearController(rng.normal(0, 0.1, (3, 288)), np.array([0.0, 1.0, 0.0]))
    controller.save(agent_dir / agents.ALGORITHMS["cmaes"].model_files["best"])
    return agent_dir


def test_mp4_shows_the_evaluation_episode(controller_dir, tmp_path):
    result = play(controller_dir, tmp_path / "episode.mp4", seed=1_000_003, max_episode_steps=STEPS)
    evaluation = evaluate_agent(controller_dir, seeds=[1_000_003], workers=0, max_episode_steps=STEPS)
    assert result.length == STEPS and result.episode_return == pytest.approx(evaluation.returns[0], abs=1e-9)
    video = cv2.VideoCapture(str(result.video))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == STEPS
    assert int(video.get(cv2.CAP_PROP_FRAME_WIDTH)) == 3 * PANEL
    assert int(video.get(cv2.CAP_PROP_FRAME_HEIGHT)) == PANEL + BAR
    ok, frame = video.read()
    assert ok and frame.std() > 5  # a picture, not a blank


def test_gif_is_subsampled_and_small(controller_dir, tmp_path):
    result = play(controller_dir, tmp_path / "episode.gif", max_episode_steps=STEPS)
    with Image.open(result.video) as gif:
        assert gif.n_frames == -(-STEPS // 3)
        assert gif.size == (3 * PANEL // 2, (PANEL + BAR) // 2)
    assert result.video.stat().st_size < 2_000_000


def test_bad_video_paths_are_one_line_errors(controller_dir, tmp_path, capsys):
    with pytest.raises(UserError, match=r"give a \.mp4 or \.gif"):
        play(controller_dir, tmp_path / "episode.avi", max_episode_steps=STEPS)
    (tmp_path / "afile").touch()
    with pytest.raises(UserError, match="a folder on its path is a file"):
        play(controller_dir, tmp_path / "afile" / "episode.mp4", max_episode_steps=STEPS)
    with pytest.raises(SystemExit) as exit_info:
        main(["play", str(controller_dir), "--video", str(tmp_path / "x.txt")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    with pytest.raises(SystemExit):
        main(["play", str(tmp_path / "nowhere"), "--video", str(tmp_path / "x.mp4")])
    assert "no such folder" in capsys.readouterr().err


def test_trace_is_the_evaluation_episode_frame_by_frame(controller_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)  # a trace alone plays without a window
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    result = play(controller_dir, trace=tmp_path / "trace.csv", seed=1_000_003, max_episode_steps=STEPS)
    evaluation = evaluate_agent(controller_dir, seeds=[1_000_003], workers=0, max_episode_steps=STEPS)
    assert result.video is None and result.episode_return == pytest.approx(evaluation.returns[0], abs=1e-9)
    with open(result.trace, newline="") as file:
        rows = list(csv.DictReader(file))
    assert [int(row["frame"]) for row in rows] == list(range(1, STEPS + 1))
    assert float(rows[-1]["episode_return"]) == pytest.approx(result.episode_return)
    assert sum(float(row["reward"]) for row in rows) == pytest.approx(result.episode_return)
    assert all(0.0 <= float(row["gas"]) <= 1.0 and 0.0 <= float(row["brake"]) <= 1.0 for row in rows)
    tiles = [int(row["tiles"]) for row in rows]
    assert tiles == sorted(tiles) and int(rows[0]["track_tiles"]) > tiles[-1]
    assert max(float(row["speed"]) for row in rows) > 1.0  # the controller's gas moves the car
    assert int(rows[0]["wheels_on_road"]) == 4  # every track starts with the car on the road

    main(
        [
            "play",
            str(controller_dir),
            "--trace",
            str(tmp_path / "again.csv"),
            "--seed",
            "1000003",
            "--max-steps",
            str(STEPS),
        ]
    )
    out = capsys.readouterr().out
    assert "wrote" in out and ("longest standstill" in out or "never stood still" in out)
    assert (tmp_path / "again.csv").read_bytes() == result.trace.read_bytes()  # the same episode again


def test_longest_standstill_is_the_longest_slow_run():
    def rows(speeds):
        return [TraceRow(i + 1, -0.1, -0.1 * (i + 1), v, 0.0, 0.0, 0.0, 0, 10, 4) for i, v in enumerate(speeds)]

    assert longest_standstill(rows([5.0, 0.5, 0.2, 9.0, 0.0, 0.0, 0.0])) == (5, 3)  # the run at the end counts
    assert longest_standstill(rows([0.0, 0.0, 3.0, 0.1])) == (1, 2)
    assert longest_standstill(rows([2.0, 3.0])) is None


def test_bad_trace_path_is_a_one_line_error(controller_dir, tmp_path):
    with pytest.raises(UserError, match=r"^trace '.*trace\.txt': give a \.csv file name$"):
        play(controller_dir, trace=tmp_path / "trace.txt", max_episode_steps=STEPS)
    (tmp_path / "afile").touch()
    with pytest.raises(UserError, match=r"^trace '.*trace\.csv': '.*afile' is a file, not a folder$"):
        play(controller_dir, trace=tmp_path / "afile" / "trace.csv", max_episode_steps=STEPS)
