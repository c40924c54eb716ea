"""``pretrained:NAME`` wherever a world model or agent folder is accepted, and the models shipped in pretrained/."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_worldmodel.agents import load_agent, train_agent
from sb3_worldmodel.envs import make_raw_env
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import PRETRAINED_ENV, file_sha256, pretrained_dir, resolve_path
from sb3_worldmodel.models.device import cpu_fingerprint
from sb3_worldmodel.wrappers import WorldModelObsWrapper

SHIPPED = Path(__file__).resolve().parents[1] / "pretrained"


@pytest.fixture
def shelf(wm_path, tmp_path, monkeypatch) -> Path:
    """A pretrained folder with a world model ``tiny-wm`` and a CMA-ES agent ``tiny-cmaes`` trained on it."""
    folder = tmp_path / "shelf"
    folder.mkdir()
    shutil.copyfile(wm_path, folder / "tiny-wm.pt")
    monkeypatch.setenv(PRETRAINED_ENV, str(folder))
    config = {"generations": 1, "popsize": 4, "eval_every": 1, "eval_episodes": 1, "max_episode_steps": 10}
    train_agent("cmaes", folder / "tiny-cmaes", "pretrained:tiny-wm", config=config, workers=0, progress_bar=False)
    return folder


def test_names_resolve_to_shipped_world_models_and_agents(shelf):
    assert resolve_path("pretrained:tiny-wm") == shelf / "tiny-wm.pt"
    assert resolve_path("pretrained:tiny-cmaes") == shelf / "tiny-cmaes"
    assert resolve_path("runs/x/world_model.pt") == Path("runs/x/world_model.pt")
    env = WorldModelObsWrapper(make_raw_env(max_episode_steps=5), "pretrained:tiny-wm")
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape
    env.close()
    agent = load_agent("pretrained:tiny-cmaes")
    assert agent.algo == "cmaes" and agent.agent_dir == shelf / "tiny-cmaes"
    info = json.loads((shelf / "tiny-cmaes" / "agent.json").read_text())
    assert info["world_model"]["relpath"] == "../tiny-wm.pt"


def test_unknown_name_lists_the_shipped_ones(shelf):
    with pytest.raises(UserError, match=r"'pretrained:nope': no pretrained model .*tiny-cmaes, tiny-wm"):
        resolve_path("pretrained:nope")


def test_cli_evaluates_a_pretrained_agent_by_name(shelf, tmp_path):
    env = {"PATH": str(Path(sys.executable).parent), PRETRAINED_ENV: str(shelf), "SDL_VIDEODRIVER": "dummy"}
    out = subprocess.run(
        [sys.executable, "-m", "sb3_worldmodel.cli", "evaluate", "pretrained:tiny-cmaes", "--episodes", "1"]
        + ["--max-steps", "10", "--workers", "0"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    assert "tiny-cmaes" in out.stdout


def test_collect_takes_a_pretrained_agent_by_name(shelf, tmp_path):
    from sb3_worldmodel.data.collect import CollectConfig, collect_rollouts
    from sb3_worldmodel.data.rollouts import read_manifest

    out = tmp_path / "rollouts"
    config = CollectConfig(str(out), rollouts=1, workers=1, policy="pretrained:tiny-cmaes", max_steps=5, progress=False)
    assert collect_rollouts(config, load_policy=load_agent).collected == 1
    assert next(iter(read_manifest(out).values()))["policy"] == str((shelf / "tiny-cmaes").resolve())


def manifest() -> dict:
    return json.loads((SHIPPED / "manifest.json").read_text())


@pytest.mark.skipif(not (SHIPPED / "manifest.json").is_file(), reason="no models shipped")
def test_shipped_models_match_their_manifest_and_load(monkeypatch):
    monkeypatch.delenv(PRETRAINED_ENV, raising=False)
    assert pretrained_dir() == SHIPPED
    assert sum(p.stat().st_size for p in SHIPPED.rglob("*") if p.is_file()) <= 30 * 2**20
    for name, entry in manifest().items():
        for file, sha in entry["files"].items():
            assert file_sha256(SHIPPED / file) == sha, f"{name}: {file}"
        if entry["kind"] == "agent":
            agent = load_agent(f"pretrained:{name}")
            world_model = manifest()[entry["world_model"]]
            assert agent.info["world_model"]["sha256"] in world_model["files"].values()
            assert entry["score"]["episodes"] == 100 and entry["command"].startswith("sb3-wm ")


@pytest.mark.skipif(not (SHIPPED / "manifest.json").is_file(), reason="no models shipped")
def test_shipped_agents_play_their_recorded_first_episode_again(monkeypatch):
    from sb3_worldmodel.evaluate import evaluate_agent

    monkeypatch.delenv(PRETRAINED_ENV, raising=False)
    shipped = manifest()
    best: dict[str, str] = {}  # algorithm -> its best-scoring shipped agent
    for name, entry in shipped.items():
        if entry["kind"] != "agent":
            continue
        recorded = json.loads((SHIPPED / name / "eval.json").read_text())
        assert recorded["mean"] == pytest.approx(entry["score"]["mean"])
        algo = json.loads((SHIPPED / name / "agent.json").read_text())["algo"]
        if algo not in best or entry["score"]["mean"] > shipped[best[algo]]["score"]["mean"]:
            best[algo] = name
    assert len(best) >= 3
    # One full episode for each algorithm's code path, by its best agent: its exact return on the kind of CPU that
    # scored it. On another the world model's float sums differ in the last bits and the episode drifts apart, so
    # there it must only land within the recorded episodes' range. The other agents and the world models run the
    # same code on the files their scores were measured on, which test_shipped_models_match_their_manifest_and_load
    # checks by sha256.
    for name in best.values():
        recorded = json.loads((SHIPPED / name / "eval.json").read_text())
        result = evaluate_agent(f"pretrained:{name}", episodes=1, seed=recorded["seeds"][0], workers=0)
        if recorded.get("cpu") == cpu_fingerprint():
            assert list(result.returns) == pytest.approx(recorded["returns"][:1], abs=1e-6), name
        else:
            assert recorded["min"] <= result.returns[0] <= recorded["max"], name
