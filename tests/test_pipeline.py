"""
`sb3-wm pipeline --preset smoke` end to end in a temporary folder, then again (every stage skipped), from a wheel
of the project installed outside the checkout: the presets and experiments ship inside the package.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_worldmodel.agents.algorithms import PPOConfig
from sb3_worldmodel.agents.registry import load_config
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.pipeline import PipelineConfig, load_pipeline_config, read_experiments
from sb3_worldmodel.pipeline.report import COLUMNS, PAPER_TABLE, agent_folder

CHECKOUT = Path(__file__).resolve().parents[1]
WHEEL_SOURCES = ("pyproject.toml", "README.md", "sb3_worldmodel", "train", "pretrained")
"""What the wheel is built from (copied, so the build leaves nothing in the checkout)."""


@pytest.fixture(scope="module")
def wheel_install(tmp_path_factory) -> Path:
    """The project built as a wheel and installed (without its dependencies, which are here) into a folder."""
    tmp = tmp_path_factory.mktemp("wheel")
    source = tmp / "source"
    source.mkdir()
    for name in WHEEL_SOURCES:
        if (CHECKOUT / name).is_dir():
            shutil.copytree(CHECKOUT / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy(CHECKOUT / name, source / name)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    build = subprocess.run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp / "dist"), str(source)],
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0, build.stderr[-3000:]
    (wheel,) = (tmp / "dist").glob("sb3_worldmodel-*.whl")
    site = tmp / "site"
    install = subprocess.run(
        [*pip, "install", "--no-deps", "--target", str(site), str(wheel)], capture_output=True, text=True
    )
    assert install.returncode == 0, install.stderr[-3000:]
    return site


def run_smoke_pipeline(site: Path, run_dir, *extra: str, timeout: int = 600) -> subprocess.CompletedProcess:
    """`sb3-wm pipeline --preset smoke --out RUN_DIR` in a subprocess, from the wheel in ``site``, run from the
    run folder's parent (outside the checkout)."""
    run_dir = Path(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "sb3_worldmodel.cli", "pipeline", "--preset", "smoke", "--out", str(run_dir)]
    env = {**os.environ, "PYTHONPATH": str(site)}
    return subprocess.run(
        [*command, "--no-progress", *extra],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=run_dir.parent,
    )


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory, wheel_install):
    run_dir = tmp_path_factory.mktemp("pipeline") / "smoke"
    first = run_smoke_pipeline(wheel_install, run_dir, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    return run_dir, first


def test_the_wheel_is_what_runs(wheel_install, tmp_path):
    probe = "import sb3_worldmodel.pipeline.config as c, sb3_worldmodel; print(sb3_worldmodel.__file__)"
    env = {**os.environ, "PYTHONPATH": str(wheel_install)}
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    assert Path(run.stdout.strip()).is_relative_to(wheel_install)
    presets = sorted(p.name for p in (wheel_install / "sb3_worldmodel" / "train" / "presets").glob("*.yaml"))
    assert presets == ["cpu.yaml", "full.yaml", "quick.yaml", "smoke.yaml", "solve.yaml"]


def test_shipped_models_load_by_name_from_the_wheel(wheel_install, tmp_path):
    """pretrained:NAME from a regular install, run outside the checkout: the models ship inside the wheel."""
    if not (CHECKOUT / "pretrained" / "manifest.json").is_file():
        pytest.skip("no models shipped")
    env = {k: v for k, v in os.environ.items() if k != "SB3WM_PRETRAINED"} | {"PYTHONPATH": str(wheel_install)}
    probe = (
        "from sb3_worldmodel.files import resolve_path; from sb3_worldmodel.agents import load_agent; "
        "print(resolve_path('pretrained:wm2-quick')); print(load_agent('pretrained:cmaes-wm2-quick-pop24').algo)"
    )
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    path, algo = run.stdout.split()
    assert Path(path).is_relative_to(wheel_install) and Path(path).is_file() and algo == "cmaes"
    command = [sys.executable, "-m", "sb3_worldmodel.cli", "evaluate", "pretrained:cmaes-wm1-quick", "--episodes", "1"]
    command += ["--max-steps", "20", "--workers", "0", "--out", str(tmp_path / "eval.json"), "--no-progress"]
    run = subprocess.run(command, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert json.loads((tmp_path / "eval.json").read_text())["lengths"] == [20]


def test_smoke_pipeline_runs_every_stage_and_reports_every_cell(smoke_run):
    run_dir, first = smoke_run
    report = (run_dir / "report.md").read_text()
    assert "not run" not in report
    for algo in PAPER_TABLE:  # the smoke preset runs the paper's agents (experiments 1-6)
        for column in COLUMNS:
            result = json.loads((run_dir / "agents" / agent_folder(algo, column) / "eval.json").read_text())
            assert len(result["returns"]) == 2
    figures = ("fig4_cmaes.png", "fig5_training.png", "returns_histograms.png", "vae_reconstructions_wm1.png")
    for figure in (*figures, "vae_reconstructions_wm2.png"):
        assert (run_dir / "figures" / figure).stat().st_size > 1000
        assert f"figures/{figure}" in report
    stages = sorted(p.stem for p in (run_dir / "stages").glob("*.json"))
    assert "collect-wm2-policy" in stages and "train-mdrnn-wm2" in stages and "evaluate-ddpg-pixels" in stages
    frames = {name: json.loads((run_dir / "stages" / f"{name}.json").read_text())["env_frames"] for name in stages}
    assert frames["collect-wm2-random"] == 2 * 40 and frames["collect-wm2-policy"] == 2 * 50  # own step cut
    trials = {
        column: json.loads((run_dir / "agents" / agent_folder("cmaes", column) / "agent.json").read_text())["config"][
            "trials"
        ]
        for column in ("wm1", "wm2")
    }
    assert trials == {"wm1": 1, "wm2": 2}  # wm2_agents applies on WM2 only
    assert "| CMA-ES |" in first.stdout  # the summary prints Table I
    assert (run_dir / "videos" / "best.mp4").stat().st_size > 1000 and "(videos/best.mp4)" in report


def test_smoke_pipeline_rerun_skips_every_stage(smoke_run, wheel_install):
    run_dir, _ = smoke_run
    stages = len(list((run_dir / "stages").glob("*.json")))
    again = run_smoke_pipeline(wheel_install, run_dir, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("done already, skipped") == stages
    assert "0 stage(s) run" in again.stdout


def test_run_folder_with_other_settings_is_refused(smoke_run, wheel_install, tmp_path):
    run_dir, _ = smoke_run
    other = tmp_path / "other.yaml"
    other.write_text("eval_episodes: 3\n")
    run = run_smoke_pipeline(wheel_install, run_dir, "--config", str(other), timeout=120)
    assert run.returncode == 2 and "eval_episodes" in run.stderr and "Traceback" not in run.stderr


def test_every_preset_and_experiment_file_loads():
    assert sorted(read_experiments()) == [1, 2, 3, 4, 5, 6]
    for preset in ("smoke", "quick", "cpu", "solve", "full"):
        assert isinstance(load_pipeline_config(preset), PipelineConfig)


def test_bad_pipeline_settings_are_named(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("rollouts_typo: 3\n")
    with pytest.raises(UserError, match="rollouts_typo"):
        load_pipeline_config("smoke", bad)
    with pytest.raises(UserError, match="^preset: unknown preset 'huge'; choose one of"):
        load_pipeline_config("huge")
    bad.write_text("vae: {epochz: 3}\n")
    with pytest.raises(UserError, match="vae: unknown or pipeline-set setting.*epochz"):
        load_pipeline_config("smoke", bad)
    bad.write_text("wm2_agents: {cmaes: {trails: 2}}\n")
    with pytest.raises(UserError, match="wm2_agents: cmaes.*trails"):
        load_pipeline_config("smoke", bad)
    bad.write_text("wm2_agents: {sax: {}}\n")
    with pytest.raises(UserError, match="wm2_agents: unknown algorithm.*sax"):
        load_pipeline_config("smoke", bad)
    bad.write_text("mdrnn: {seed: 3}\n")
    with pytest.raises(UserError, match="mdrnn: unknown or pipeline-set setting.*seed"):
        load_pipeline_config("smoke", bad)


def test_agent_sections_apply_per_column_and_a_config_key_starts_from_that_config(tmp_path, monkeypatch):
    override = tmp_path / "override.yaml"
    override.write_text(
        "agents: {ppo: {config: ppo_best, timesteps: 1000}}\n"
        "baseline_agents: {ppo: {config: ppo, n_envs: 2}}\n"
        "wm2_agents: {ppo: {batch_size: 64}}\n"
    )
    config = load_pipeline_config("smoke", override)
    tuned = load_config("ppo", "ppo_best")
    wm1, wm2, baseline = (load_config("ppo", config.agent_settings("ppo", c)) for c in ("wm1", "wm2", "baseline"))
    assert (wm1.timesteps, wm1.n_steps, wm1.use_sde, wm1.batch_size) == (1000, tuned.n_steps, True, tuned.batch_size)
    assert (wm2.timesteps, wm2.n_steps, wm2.batch_size) == (1000, tuned.n_steps, 64)  # over agents, on WM2 only
    assert (baseline.timesteps, baseline.n_envs, baseline.use_sde) == (PPOConfig().timesteps, 2, False)
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "short.yaml").write_text("algo: ppo\nn_steps: 48\n")
    (tmp_path / "configs" / "run.yaml").write_text("wm2_agents: {ppo: {config: short.yaml}}\n")
    monkeypatch.chdir(tmp_path / "configs")  # beside the file, and from elsewhere: the same file
    here = load_pipeline_config("smoke", "run.yaml")
    monkeypatch.chdir(tmp_path.parent)
    elsewhere = load_pipeline_config("smoke", tmp_path / "configs" / "run.yaml")
    assert here.to_dict() == elsewhere.to_dict()
    assert load_config("ppo", elsewhere.agent_settings("ppo", "wm2")).n_steps == 48
    override.write_text("agents: {ppo: {config: no_such_config}}\n")
    with pytest.raises(UserError, match="agents: ppo: config 'no_such_config'.*shipped: .*ppo_best"):
        load_pipeline_config("smoke", override)
    override.write_text("baseline_agents: {ppo: {config: sac_best}}\n")
    with pytest.raises(UserError, match="baseline_agents: ppo: config 'sac_best': is a config for 'sac', not 'ppo'"):
        load_pipeline_config("smoke", override)
    override.write_text("wm2_agents: {ppo: {config: 3}}\n")
    with pytest.raises(UserError, match="wm2_agents: ppo: config: must be the name"):
        load_pipeline_config("smoke", override)
    override.write_text("agents: {ppo: 3}\n")
    with pytest.raises(UserError, match="agents: ppo: must be a mapping of settings, got 3"):
        load_pipeline_config("smoke", override)


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="needs a machine without CUDA")
def test_the_device_setting_reaches_vae_training(tmp_path):
    from sb3_worldmodel.pipeline import Pipeline

    config = dataclasses.replace(load_pipeline_config("smoke", experiments=[2]), device="cuda", workers=1)
    with pytest.raises(UserError, match="^device cuda: CUDA is not available"):
        Pipeline(config, tmp_path / "run", progress=False).run()
    assert (tmp_path / "run" / "stages" / "collect-wm1.json").is_file()  # it failed in train-vae, the next stage
    assert not (tmp_path / "run" / "stages" / "train-vae-wm1.json").exists()


def test_a_run_folder_from_before_a_new_setting_still_resumes(tmp_path):
    from sb3_worldmodel.pipeline import Pipeline

    config = load_pipeline_config("smoke")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    older = {k: v for k, v in config.to_dict().items() if k not in ("wm2_agents", "policy_rollout_max_steps")}
    (run_dir / "config.json").write_text(json.dumps(older))
    with pytest.raises(UserError, match="policy_rollout_max_steps"):  # smoke sets it: not the default
        Pipeline(config, run_dir, progress=False)._prepare()
    config = dataclasses.replace(config, policy_rollout_max_steps=None, wm2_agents={})
    Pipeline(config, run_dir, progress=False)._prepare()  # at their defaults, the missing fields match
    assert json.loads((run_dir / "config.json").read_text())["wm2_agents"] == {}


_KILLED_STAGE = """
import sys, time
from sb3_worldmodel.pipeline import Pipeline, stages
stages.STAGE_TIME_EVERY = 0.1
Pipeline(stages.PipelineConfig(), sys.argv[1], progress=False)._stage("collect-wm1", lambda: time.sleep(600))
"""


def test_a_stage_killed_without_warning_and_resumed_records_the_time_of_both_calls(tmp_path):
    import signal
    import time

    from sb3_worldmodel.pipeline import Pipeline

    unfinished = tmp_path / "stages" / "collect-wm1.unfinished"

    def seconds_so_far() -> float:  # written atomically: never half a file
        return json.loads(unfinished.read_text())["seconds"] if unfinished.is_file() else 0.0

    call = subprocess.Popen([sys.executable, "-c", _KILLED_STAGE, str(tmp_path)])
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and seconds_so_far() < 0.5 and call.poll() is None:
            time.sleep(0.1)
    finally:
        call.send_signal(signal.SIGKILL)
        call.wait()
    killed_at = json.loads(unfinished.read_text())
    assert killed_at["calls"] == 1 and killed_at["seconds"] >= 0.5

    Pipeline(PipelineConfig(), tmp_path, progress=False)._stage("collect-wm1", lambda: (time.sleep(0.2), (7, ""))[1])
    record = json.loads((tmp_path / "stages" / "collect-wm1.json").read_text())
    assert record["calls"] == 2 and record["seconds"] >= killed_at["seconds"] + 0.2 and record["env_frames"] == 7
    assert not unfinished.exists()


def test_an_unreadable_time_so_far_is_reported_and_left_out(tmp_path, capsys):
    from sb3_worldmodel.pipeline import Pipeline

    (tmp_path / "stages").mkdir()
    (tmp_path / "stages" / "train-vae-wm1.unfinished").write_text('{"seconds": 12')  # cut off mid-write by hand
    Pipeline(PipelineConfig(), tmp_path, progress=False)._stage("train-vae-wm1", lambda: (None, "done"))
    assert "train-vae-wm1.unfinished: unreadable" in capsys.readouterr().out
    record = json.loads((tmp_path / "stages" / "train-vae-wm1.json").read_text())
    assert record["calls"] == 1 and record["seconds"] < 12


def test_runs_above_one_add_a_test_split_study_per_agent_that_fills_its_table1_cell(tmp_path):
    from sb3_worldmodel.pipeline.stages import run_pipeline
    from sb3_worldmodel.results import write_results_page
    from sb3_worldmodel.study import read_study

    settings = tmp_path / "tiny.yaml"
    settings.write_text(
        "workers: 1\nwm1_rollouts: 2\nrollout_max_steps: 20\neval_episodes: 2\neval_max_episode_steps: 15\nruns: 2\n"
        "vae: {epochs: 1, batch_size: 16, val_fraction: 0.5, tensorboard: false}\n"
        "mdrnn: {epochs: 1, seq_len: 8, batch_size: 4, val_fraction: 0.5, tensorboard: false}\n"
        "agents:\n  cmaes: {generations: 1, popsize: 3, eval_every: 1, eval_episodes: 1, max_episode_steps: 15,"
        " workers: 0}\n"
    )
    out = tmp_path / "run"
    run_pipeline("smoke", settings, out, experiments=[2], progress=False)
    study = read_study(out / "studies" / "cmaes-wm1" / "study.json")
    assert study["table1_column"] == "WM1" and study["split"] == "test" and study["algo"] == "cmaes"
    assert [(r["seed"], r["adopted"]) for r in study["runs"]] == [(0, True), (1, False)]
    validation = json.loads((out / "agents" / "cmaes-wm1" / "eval.json").read_text())
    assert validation["split"] == "validation" and study["runs"][0]["model_sha256"] == validation["model_sha256"]
    page = tmp_path / "page.md"
    page.write_text("<!-- results:table1 -->\n<!-- /results:table1 -->\n")
    shutil.copy(out / "studies" / "cmaes-wm1" / "study.json", tmp_path / "cell.json")
    write_results_page(tmp_path, page, figure=None)
    cma_row = next(line for line in page.read_text().splitlines() if line.startswith("| CMA-ES"))
    assert cma_row.split(" | ")[3].startswith(f"[{study['summary']['mean']['value']:.1f} [") and "n = 2" in cma_row


def test_the_solve_preset_trains_its_wm2_controller_with_cmaes_best():
    import dataclasses

    from sb3_worldmodel.agents.registry import load_config
    from sb3_worldmodel.pipeline.config import load_pipeline_config

    solve = load_config("cmaes", load_pipeline_config("solve").agent_settings("cmaes", "wm2"))
    assert solve == dataclasses.replace(load_config("cmaes", "cmaes_best"), batch_episodes=4)
