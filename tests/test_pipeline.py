"""`sb3-wm pipeline --preset smoke` end to end in a temporary folder, then again (every stage skipped)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sb3_worldmodel.errors import UserError
from sb3_worldmodel.pipeline import PipelineConfig, load_pipeline_config, read_experiments
from sb3_worldmodel.report import ALGOS, COLUMNS, agent_folder


def run_smoke_pipeline(run_dir, *extra: str, timeout: int = 600) -> subprocess.CompletedProcess:
    """`sb3-wm pipeline --preset smoke --out RUN_DIR` in a subprocess."""
    command = [sys.executable, "-m", "sb3_worldmodel.cli", "pipeline", "--preset", "smoke", "--out", str(run_dir)]
    return subprocess.run([*command, "--no-progress", *extra], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("pipeline") / "smoke"
    first = run_smoke_pipeline(run_dir, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    return run_dir, first


def test_smoke_pipeline_runs_every_stage_and_reports_every_cell(smoke_run):
    run_dir, first = smoke_run
    report = (run_dir / "report.md").read_text()
    assert "not run" not in report
    for algo in ALGOS:
        for column in COLUMNS:
            result = json.loads((run_dir / "agents" / agent_folder(algo, column) / "eval.json").read_text())
            assert len(result["returns"]) == 2
    for figure in ("fig4_cmaes.png", "fig5_training.png", "vae_reconstructions_wm1.png", "vae_reconstructions_wm2.png"):
        assert (run_dir / "figures" / figure).stat().st_size > 1000
        assert f"figures/{figure}" in report
    stages = sorted(p.stem for p in (run_dir / "stages").glob("*.json"))
    assert "collect-wm2-policy" in stages and "train-mdrnn-wm2" in stages and "evaluate-ddpg-pixels" in stages
    assert "| CMA-ES |" in first.stdout  # the summary prints Table I


def test_smoke_pipeline_rerun_skips_every_stage(smoke_run):
    run_dir, _ = smoke_run
    stages = len(list((run_dir / "stages").glob("*.json")))
    again = run_smoke_pipeline(run_dir, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("done already, skipped") == stages
    assert "0 stage(s) run" in again.stdout


def test_run_folder_with_other_settings_is_refused(smoke_run, tmp_path):
    run_dir, _ = smoke_run
    other = tmp_path / "other.yaml"
    other.write_text("eval_episodes: 3\n")
    run = run_smoke_pipeline(run_dir, "--config", str(other), timeout=120)
    assert run.returncode == 2 and "eval_episodes" in run.stderr and "Traceback" not in run.stderr


def test_every_preset_and_experiment_file_loads():
    assert sorted(read_experiments()) == [1, 2, 3, 4, 5, 6]
    for preset in ("smoke", "quick", "cpu", "full"):
        assert isinstance(load_pipeline_config(preset), PipelineConfig)


def test_bad_pipeline_settings_are_named(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("rollouts_typo: 3\n")
    with pytest.raises(UserError, match="rollouts_typo"):
        load_pipeline_config("smoke", bad)
    with pytest.raises(UserError, match="unknown preset"):
        load_pipeline_config("huge")
    bad.write_text("vae: {epochz: 3}\n")
    with pytest.raises(UserError, match="vae: unknown or pipeline-set setting.*epochz"):
        load_pipeline_config("smoke", bad)
    bad.write_text("mdrnn: {seed: 3}\n")
    with pytest.raises(UserError, match="mdrnn: unknown or pipeline-set setting.*seed"):
        load_pipeline_config("smoke", bad)
