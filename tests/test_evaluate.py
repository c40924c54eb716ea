"""`sb3-wm evaluate`: fixed seeds, parallel == serial, JSON and video output, and clear errors on bad input."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from sb3_worldmodel import cli
from sb3_worldmodel.agents import AgentSpec, EpisodeRunner, load_agent, train_agent
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.evaluate import EvalResult, compare_with_record, evaluate_agent, evaluate_folder
from sb3_worldmodel.files import PRETRAINED_ENV
from sb3_worldmodel.models.device import cpu_fingerprint
from sb3_worldmodel.models.world_model import init_world_model

STEPS = 40  # episode length of every evaluation here


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def ppo_dir(wm_path, tmp_path_factory):
    """A tiny PPO agent on the untrained world model."""
    out = tmp_path_factory.mktemp("agents") / "ppo"
    config = {"max_episode_steps": 20, "eval_episodes": 1, "eval_every": 40, "vec_env": "dummy", "n_envs": 2}
    train_agent("ppo", out, wm_path, config=config, timesteps=40, device="cpu", progress_bar=False)
    return out


@pytest.fixture(scope="module")
def cmaes_dir(tmp_path_factory):
    """A tiny CMA-ES agent with its own world-model file (the hash test changes it)."""
    root = tmp_path_factory.mktemp("cmaes")
    init_world_model(seed=0).save(root / "world_model.pt")
    config = {"max_episode_steps": 20, "eval_episodes": 1, "popsize": 3, "sigma0": 1.0}
    train_agent("cmaes", root / "agent", root / "world_model.pt", config=config, generations=1, workers=0)
    return root / "agent"


def test_same_seed_same_evaluation(ppo_dir):
    first = evaluate_agent(ppo_dir, episodes=3, seed=7, workers=0, max_episode_steps=STEPS)
    second = evaluate_agent(ppo_dir, episodes=3, seed=7, workers=0, max_episode_steps=STEPS)
    assert first.seeds == [7, 8, 9] and first.returns == second.returns and first.lengths == second.lengths
    assert first.mean == pytest.approx(np.mean(first.returns)) and first.min <= first.mean <= first.max


def test_parallel_equals_serial(ppo_dir):
    serial = evaluate_agent(ppo_dir, episodes=3, workers=0, max_episode_steps=STEPS)
    serial_stochastic = evaluate_agent(ppo_dir, episodes=3, workers=0, deterministic=False, max_episode_steps=STEPS)
    agent = load_agent(ppo_dir)
    obs, _ = agent.make_env(max_episode_steps=STEPS).reset(seed=0)
    assert not np.array_equal(agent.predict(obs, deterministic=False)[0], agent.predict(obs, deterministic=True)[0])
    spec = AgentSpec(str(ppo_dir), "best", max_episode_steps=STEPS)
    with EpisodeRunner(spec, workers=2) as runner:  # one pool for both modes: workers load the agent once
        returns, lengths = runner.run(serial.seeds, deterministic=True)
        stochastic, _ = runner.run(serial.seeds, deterministic=False)
    assert returns.tolist() == serial.returns and lengths.tolist() == serial.lengths
    assert stochastic.tolist() == serial_stochastic.returns


def test_sampled_gsde_episodes_depend_on_the_seed_alone(wm_path, tmp_path):
    import torch

    from sb3_worldmodel.agents.episodes import run_episode

    out = tmp_path / "gsde"
    config = {"max_episode_steps": 20, "eval_episodes": 1, "eval_every": 40, "vec_env": "dummy", "n_envs": 2}
    train_agent("ppo", out, wm_path, config={**config, "use_sde": True}, timesteps=40, device="cpu", progress_bar=False)

    def sampled_actions(torch_seed_before_loading: int, episode_seed: int) -> list[np.ndarray]:
        torch.manual_seed(torch_seed_before_loading)  # another history of torch's generator before the load
        agent = load_agent(out)
        actions = []
        run_episode(
            agent,
            agent.make_env(max_episode_steps=STEPS),
            episode_seed,
            False,
            on_step=lambda step: actions.append(step.action),
        )
        return actions

    # SB3 draws gSDE's exploration matrix as it builds the policy, from the seed saved in the model file, so a
    # sampled episode is a function of (policy, seed) whatever torch's generator did before the load
    assert np.array_equal(sampled_actions(1, 5), sampled_actions(2, 5))
    assert not np.array_equal(sampled_actions(1, 5), sampled_actions(1, 6))


def test_cli_writes_json_and_video(cmaes_dir, tmp_path, capsys):
    videos = tmp_path / "videos"
    cli.main(
        ["evaluate", str(cmaes_dir), "--episodes", "2", "--workers", "0", "--max-steps", "15", "--video", str(videos)]
    )
    captured = capsys.readouterr()
    assert "±" in captured.out and "min" in captured.out and "max" in captured.out
    assert "evaluate: 100%" in captured.err and "2/2" in captured.err  # the progress bar, episodes done
    data = json.loads((cmaes_dir / "eval.json").read_text())
    assert data["seeds"] == [1_000_000, 1_000_001] and len(data["returns"]) == 2 and data["lengths"] == [15, 15]
    assert data["algo"] == "cmaes" and data["mean"] == pytest.approx(np.mean(data["returns"]))
    # paths relative to the JSON's folder: they stay right when the folder moves (shipped agents)
    assert data["agent_dir"] == "."
    assert (cmaes_dir / data["world_model"]["path"]).resolve() == (cmaes_dir / "../world_model.pt").resolve()
    assert [(cmaes_dir / v).resolve() for v in data["videos"]] == [(videos / "episode-1000000.mp4").resolve()]
    video = cv2.VideoCapture(str(videos / "episode-1000000.mp4"))
    frames = int(video.get(cv2.CAP_PROP_FRAME_COUNT))
    video.release()
    assert frames == 16  # the reset frame and one per step
    assert sorted(p.name for p in videos.iterdir()) == ["episode-1000000.mp4"]


def test_evaluate_folder_writes_where_asked(cmaes_dir, tmp_path):
    result, path = evaluate_folder(cmaes_dir, episodes=1, workers=0, out=tmp_path / "r.json", max_episode_steps=10)
    written = json.loads(path.read_text())
    assert path == tmp_path / "r.json" and written["returns"] == result.returns
    # the CPU that scored it, since episodes replay exactly only on the same kind
    assert written["cpu"] == cpu_fingerprint() and written["cpu"]["capability"] and written["cpu"]["model"]


def test_evaluating_a_shipped_agent_sets_it_beside_its_recorded_score(cmaes_dir, tmp_path, monkeypatch, capsys):
    shipped = tmp_path / "pretrained"
    shutil.copytree(cmaes_dir.parent, shipped)
    monkeypatch.setenv(PRETRAINED_ENV, str(shipped))
    argv = ["evaluate", "pretrained:agent", "--episodes", "2", "--seed", "5", "--workers", "0", "--max-steps", "20"]
    cli.main(argv)
    assert "recorded" not in capsys.readouterr().out  # no manifest: nothing to compare with
    written = json.loads((shipped / "agent" / "eval.json").read_text())
    keys = ("mean", "std", "min", "max", "deterministic", "max_episode_steps", "cpu")
    score = {"episodes": 2, "seed": 5, **{key: written[key] for key in keys}}
    (shipped / "manifest.json").write_text(json.dumps({"agent": {"kind": "agent", "score": score}}))
    cli.main(argv)
    out = capsys.readouterr().out
    assert f"{score['mean']:.1f} ± {score['std']:.1f} over 2 episodes from seed 5 on " in out
    assert out.splitlines()[1].endswith(": the same")

    result = evaluate_agent("pretrained:agent", episodes=2, seed=5, workers=0, max_episode_steps=20)

    def compared(**changes) -> str:
        (shipped / "manifest.json").write_text(json.dumps({"agent": {"kind": "agent", "score": {**score, **changes}}}))
        return compare_with_record("pretrained:agent", result)

    assert compared(mean=score["mean"] - 1).endswith("differs by +1.0 on the same kind of CPU")
    assert "another kind of CPU" in compared(mean=score["mean"] - 1, cpu={"model": "other", "capability": "AVX512"})
    assert "on a CPU it does not name" in compared(mean=score["mean"] - 1, cpu=None)
    assert compared(seed=6).endswith("other episodes than these, not comparable")
    assert compared(max_episode_steps=None).endswith("not comparable")
    assert compare_with_record(cmaes_dir, result) is None  # a folder, not a shipped name
    for bad in ("{not json", json.dumps({"agent": {"score": {"mean": 1.0}}})):  # cut short; a score lacking keys
        (shipped / "manifest.json").write_text(bad)
        assert compare_with_record("pretrained:agent", result).startswith(f"'{shipped / 'manifest.json'}': no readable")


def _cli_error(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    return err


def test_bad_inputs(cmaes_dir, wm_path, tmp_path, capsys):
    err = _cli_error(["evaluate", str(cmaes_dir), "--episodes", "0"], capsys)
    assert err.endswith("sb3-wm evaluate: error: argument --episodes: must be a positive integer, got 0")
    err = _cli_error(["evaluate", str(tmp_path / "nowhere")], capsys)
    assert err.endswith("nowhere': no such folder") and "\n" not in err
    (tmp_path / "empty").mkdir()
    err = _cli_error(["evaluate", str(tmp_path / "empty")], capsys)
    assert "no agent.json" in err and "\n" not in err

    broken = tmp_path / "broken"
    shutil.copytree(cmaes_dir, broken)
    (broken / "best_model.npz").unlink()
    err = _cli_error(["evaluate", str(broken), "--workers", "0"], capsys)
    assert "best_model.npz is missing" in err and "\n" not in err
    (broken / "agent.json").write_text("{not json")
    assert "agent.json is unreadable" in _cli_error(["evaluate", str(broken)], capsys)

    err = _cli_error(["train", "a2c", "--wm", wm_path, "--out", str(tmp_path / "x")], capsys)
    assert "invalid choice: 'a2c'" in err
    err = _cli_error(["train", "cmaes", "--wm", wm_path, "--out", str(tmp_path / "x"), "--timesteps", "5"], capsys)
    assert err == "sb3-wm train: error: --timesteps is for crossq/ddpg/ppo/sac/tqc, not cmaes"
    err = _cli_error(["train", "cmaes", "--pixels", "--out", str(tmp_path / "x")], capsys)
    assert err == "sb3-wm train: error: pixels: cmaes (CMA-ES) trains on world-model observations [z, h] only"
    full = tmp_path / "full"  # train_agent's out_dir: the command line names its flag
    full.mkdir()
    (full / "notes.txt").write_text("x")
    err = _cli_error(["train", "ppo", "--wm", wm_path, "--out", str(full)], capsys)
    not_empty = f"--out '{full}': folder is not empty and holds no agent.json; choose another --out"
    assert err == f"sb3-wm train: error: {not_empty}"
    err = _cli_error(["train", "ppo", "--wm", str(tmp_path / "no.pt"), "--out", str(tmp_path / "x")], capsys)
    assert err.endswith("no.pt': no such file")
    with pytest.raises(UserError, match="^workers must be >= 0, got -1$"):
        evaluate_agent(cmaes_dir, episodes=1, workers=-1)


def test_moved_run_folder_and_changed_world_model(cmaes_dir, tmp_path, capsys):
    moved = tmp_path / "moved"
    shutil.copytree(cmaes_dir.parent, moved)  # the agent finds the world model by its relative path
    cli.main(
        ["evaluate", str(moved / "agent"), "--episodes", "1", "--workers", "0", "--max-steps", "5", "--no-progress"]
    )
    assert capsys.readouterr().err == ""  # no warning, and no progress bar
    init_world_model(seed=1).save(moved / "world_model.pt")  # same shapes, other weights: another hash
    cli.main(["evaluate", str(moved / "agent"), "--episodes", "1", "--workers", "0", "--max-steps", "5"])
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warnings) == 1
    assert warnings[0].startswith("sb3-wm evaluate: warning: world model") and "changed since agent" in warnings[0]


def test_summary_counts_one_episode_in_the_singular() -> None:
    one = EvalResult(seeds=[7], returns=[812.5], lengths=[1000])
    two = EvalResult(seeds=[7, 8], returns=[800.0, 900.0], lengths=[1000, 1000])
    assert one.summary() == "812.5 ± 0.0 (min 812.5, max 812.5, 1 episode)"
    assert two.summary() == "850.0 ± 50.0 (min 800.0, max 900.0, 2 episodes)"
