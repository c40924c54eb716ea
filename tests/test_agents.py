"""PPO and DDPG with the paper's networks (world model and pixels), configs, schedules, noise and the agent folder."""

from __future__ import annotations

import csv
import dataclasses
import json
import zipfile
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import pytest
import torch

from sb3_worldmodel.agents import (
    ActionEmbeddingCritic,
    DDPGConfig,
    DecayingOUNoise,
    GaussianActor,
    PPOConfig,
    SB3AgentConfig,
    StepDecaySchedule,
    load_agent,
    load_config,
    train_agent,
    wrap_pixels,
)
from sb3_worldmodel.agents.sb3 import make_training_env
from sb3_worldmodel.data.preprocessing import Preprocessing
from sb3_worldmodel.envs import make_raw_env
from sb3_worldmodel.envs.shaping import SkippedTilePenalty
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.evaluate import evaluate_agent
from sb3_worldmodel.play import play

TRAIN_DIR = Path(__file__).resolve().parents[1] / "train" / "agents"
# Short episodes, 2 in-process envs, a selection check every 100 steps on 2 episodes.
SB3_TEST_CONFIG = {"max_episode_steps": 50, "eval_episodes": 2, "eval_every": 100, "vec_env": "dummy", "n_envs": 2}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_yaml_configs_are_the_paper_defaults():
    for algo in ("cmaes", "ppo", "ddpg"):
        config = load_config(algo, TRAIN_DIR / f"{algo}.yaml")
        assert config == load_config(algo)
    ppo = load_config("ppo")
    assert (ppo.learning_rate, ppo.n_envs, ppo.n_steps, ppo.batch_size, ppo.n_epochs) == (1e-4, 16, 20, 5, 4)
    assert (ppo.clip_range, ppo.clip_range_min, ppo.clip_range_decay, ppo.ent_coef) == (0.1, 0.01, 0.995, 0.005)
    ddpg = load_config("ddpg")
    assert (ddpg.buffer_size, ddpg.batch_size, ddpg.noise_scale, ddpg.noise_scale_min) == (100_000, 32, 1.0, 0.1)
    cmaes = load_config("cmaes")
    assert (cmaes.popsize, cmaes.trials, cmaes.sigma0) == (16, 1, 0.1)


def test_config_overrides_and_errors(tmp_path):
    path = tmp_path / "ppo.yaml"
    path.write_text("algo: ppo\nlearning_rate: 3e-4\nn_envs: 4\npi_arch: [64, 64]\n")
    config = load_config("ppo", path, n_envs=8, timesteps=None)
    assert isinstance(config, PPOConfig)
    assert config.learning_rate == 3e-4 and config.n_envs == 8 and config.pi_arch == [64, 64]
    with pytest.raises(UserError, match="is a config for 'ppo', not 'ddpg'"):
        load_config("ddpg", path)
    path.write_text("n_env: 4\n")
    with pytest.raises(UserError, match="unknown ppo setting.*n_env"):
        load_config("ppo", path)
    with pytest.raises(UserError, match="n_envs must be an integer"):
        load_config("ppo", {"n_envs": "many"})
    with pytest.raises(UserError, match="no such file"):
        load_config("ppo", tmp_path / "missing.yaml")
    with pytest.raises(UserError, match="PPO needs at least 2"):
        load_config("ppo", {"batch_size": 1})
    with pytest.raises(UserError, match=r"eval_episodes \+ final_selection_episodes: 100001 is more than the 100,000"):
        load_config("sac", {"final_selection_episodes": 99_991})
    with pytest.raises(UserError, match="unknown algorithm 'a2c'"):
        load_config("a2c")


def test_config_base_settings_are_overridden_by_the_file(tmp_path, monkeypatch):
    (tmp_path / "short.yaml").write_text("algo: sac\nbase: ablations/sac_repeat2\ntimesteps: 2000\n")
    (tmp_path / "nstep.yaml").write_text("base: short.yaml\nn_steps: 5\n")  # a file base: beside this one
    config = load_config("sac", tmp_path / "nstep.yaml", learning_starts=100)
    repeat2 = load_config("sac", "ablations/sac_repeat2")
    expected = dataclasses.replace(repeat2, timesteps=2000, n_steps=5, learning_starts=100)
    assert config == expected
    (tmp_path / "loop.yaml").write_text("base: loop2.yaml\n")
    (tmp_path / "loop2.yaml").write_text("base: loop.yaml\n")
    with pytest.raises(UserError, match=r"loop2.yaml': base: '.*loop.yaml' makes a cycle of bases"):
        load_config("sac", tmp_path / "loop.yaml")
    (tmp_path / "other.yaml").write_text("base: ppo_best\n")
    with pytest.raises(UserError, match=r"other.yaml': base: config 'ppo_best': is a config for 'ppo', not 'sac'"):
        load_config("sac", tmp_path / "other.yaml")
    (tmp_path / "tqc.yaml").write_text("algo: tqc\nbase: ablations/sac_repeat2\nn_critics: 3\n")  # TQC has SAC's
    tqc = load_config("tqc", tmp_path / "tqc.yaml")
    sac = dataclasses.asdict(load_config("sac", "ablations/sac_repeat2"))
    assert tqc.n_critics == 3 and {key: value for key, value in dataclasses.asdict(tqc).items() if key in sac} == sac
    (tmp_path / "sac.yaml").write_text("algo: sac\nbase: tqc_best\n")  # ... but SAC lacks TQC's
    with pytest.raises(UserError, match=r"sac.yaml': base: config 'tqc_best': is a config for 'tqc', not 'sac'"):
        load_config("sac", tmp_path / "sac.yaml")
    with pytest.raises(UserError, match="config 'sac_best': is a config for 'sac', not 'tqc'"):  # only as a base
        load_config("tqc", "sac_best")
    (tmp_path / "missing.yaml").write_text("base: sac_fast\n")
    with pytest.raises(UserError, match="base: config 'sac_fast': no such file, and no shipped config"):
        load_config("sac", tmp_path / "missing.yaml")
    (tmp_path / "sac_best").write_text("timesteps: 7\n")  # a bare base name is the shipped config, not this file
    (tmp_path / "bare.yaml").write_text("base: sac_best\n")
    monkeypatch.chdir(tmp_path)
    assert load_config("sac", "bare.yaml") == load_config("sac", TRAIN_DIR / "sac_best.yaml")
    (tmp_path / "list.yaml").write_text("base: [sac_best]\n")
    with pytest.raises(UserError, match="base: must name a shipped config or a YAML file"):
        load_config("sac", tmp_path / "list.yaml")


def test_clip_range_schedule_decays_per_update():
    schedule = StepDecaySchedule(0.1, 0.01, 0.995, total_timesteps=320 * 1000, timesteps_per_update=320)

    def after(updates: int) -> float:  # SB3's progress_remaining when the (updates+1)-th update runs
        return schedule(1 - 320 * (updates + 1) / (320 * 1000))

    assert after(0) == pytest.approx(0.1)
    assert after(1) == pytest.approx(0.1 * 0.995)
    assert after(10) == pytest.approx(0.1 * 0.995**10)
    assert after(999) == pytest.approx(0.01)


def test_noise_decays_after_each_episode():
    noise = DecayingOUNoise(np.zeros(3), np.full(3, 0.2), scale=1.0, decay=0.5, min_scale=0.2)
    noise.reset()  # SB3 resets at the start of learn(): no episode ran yet
    assert noise.scale == 1.0
    for expected in (0.5, 0.25, 0.2, 0.2):
        noise()
        noise.reset()
        assert noise.scale == pytest.approx(expected)


def test_pixel_wrappers():
    env = wrap_pixels(make_raw_env(max_episode_steps=10))
    obs, _ = env.reset(seed=0)
    assert obs.shape == (2, 64, 64) and obs.dtype == np.uint8 and env.observation_space.shape == (2, 64, 64)
    frame, *_ = make_raw_env().reset(seed=0)
    # the world model's resize first, then grayscale; the reset frame fills the stack
    expected = cv2.cvtColor(Preprocessing()(frame), cv2.COLOR_RGB2GRAY)
    np.testing.assert_array_equal(obs, np.stack([expected, expected]))


def _episodes(path: Path) -> list[dict]:
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def test_ppo_on_world_model_trains_resumes_and_evaluates(wm_path, tmp_path):
    out = tmp_path / "ppo"
    config = {**SB3_TEST_CONFIG, "batch_size": 20}  # 8 gradient steps per update, not the paper's 32 (CI time)
    unfused = {**config, "fused_adam": False}  # torch's default Adam
    train_agent("ppo", out, wm_path, config=unfused, timesteps=200, device="cpu", progress_bar=False)
    info = json.loads((out / "agent.json").read_text())
    assert info["algo"] == "ppo" and info["obs"] == "world_model" and info["status"] == "done"
    assert info["world_model"]["sha256"] and info["env_id"] and info["versions"]["sb3_worldmodel"]
    assert info["seeds"]["selection"] == [900_000, 900_001]
    assert {"model.zip", "best_model.zip", "episodes.csv", "selection.csv", "tb"} <= {p.name for p in out.iterdir()}
    episodes = _episodes(out / "episodes.csv")
    assert len(episodes) == 4 and {e["length"] for e in episodes} == {"50"}  # 2 envs x 2 episodes of 50 steps

    agent = load_agent(out)
    policy = agent.policy.policy
    assert [m.out_features for m in policy.mlp_extractor.policy_net if hasattr(m, "out_features")] == [256, 256]
    assert [m.out_features for m in policy.mlp_extractor.value_net if hasattr(m, "out_features")] == [1024, 1024]
    assert policy.pi_features_extractor.linear[0].in_features == 288
    from stable_baselines3 import PPO

    resumable = PPO.load(out / "model.zip")  # resuming unpickles the schedules; acting (load_agent) does not
    assert resumable.clip_range(1 - 40 / 200) == pytest.approx(0.1)

    # The data-collection contract: wrap a raw env, predict.
    env = agent.wrap_env(make_raw_env(max_episode_steps=5))
    obs, _ = env.reset(seed=0)
    action, _ = agent.predict(obs, deterministic=True)
    assert action.shape == (3,) and env.action_space.contains(action.astype(np.float32))

    # Resuming under other settings is refused (model.zip holds the old ones), and nothing is touched.
    before = (out / "agent.json").read_bytes()
    with pytest.raises(UserError, match=r"the run there has n_epochs 4, not 3; rerun with the same n_epochs"):
        train_agent("ppo", out, wm_path, config={**unfused, "n_epochs": 3}, timesteps=320, device="cpu")
    with pytest.raises(UserError, match=r"the run there has seed 0, not 1"):
        train_agent("ppo", out, wm_path, config=unfused, timesteps=320, seed=1, device="cpu")
    assert (out / "agent.json").read_bytes() == before

    # Rerunning with more timesteps resumes from the last checkpoint, its creation time and progress kept.
    train_agent("ppo", out, wm_path, config=unfused, timesteps=320, device="cpu", progress_bar=False)
    info = json.loads((out / "agent.json").read_text())
    assert info["progress"]["timesteps"] == 320 and info["config"]["fused_adam"] is False
    assert info["created"] == json.loads(before)["created"] and info["status"] == "done"
    assert len(_episodes(out / "episodes.csv")) == len(episodes) + 2

    result = evaluate_agent(out, episodes=2, workers=0, max_episode_steps=50)
    assert len(result.returns) == 2 and all(length == 50 for length in result.lengths)


def test_final_selection_replays_the_best_checks_and_keeps_the_best_over_all_their_episodes(wm_path, tmp_path):
    out = tmp_path / "ppo"
    config = {**SB3_TEST_CONFIG, "batch_size": 20, "final_selection_episodes": 2, "final_selection_top": 2}
    train_agent("ppo", out, wm_path, config=config, timesteps=300, device="cpu", progress_bar=False)
    checks = {int(row["timesteps"]): float(row["mean"]) for row in _episodes(out / "selection.csv")}
    top = sorted(checks, key=lambda t: -checks[t])[:2]
    assert len(checks) == 4 and sorted(p.name for p in (out / "candidates").iterdir()) == sorted(
        f"model_{t}.zip" for t in top
    )
    rows = _episodes(out / "final_selection.csv")
    assert [int(row["timesteps"]) for row in rows] == top
    for row in rows:
        assert float(row["check_mean"]) == checks[int(row["timesteps"])]
        assert float(row["mean"]) == pytest.approx((float(row["check_mean"]) + float(row["final_mean"])) / 2)
    winner = max(rows, key=lambda row: float(row["mean"]))
    assert [row["chosen"] for row in rows] == ["1" if row is winner else "0" for row in rows]
    t = int(winner["timesteps"])
    assert (out / "best_model.zip").read_bytes() == (out / "candidates" / f"model_{t}.zip").read_bytes()
    info = json.loads((out / "agent.json").read_text())
    assert info["seeds"]["final_selection"] == [900_002, 900_003]
    assert info["progress"]["best_timesteps"] == t and info["progress"]["final_selection"]["episodes"] == 4
    # 4 checks (at 100, 200, 300 and 320, where PPO ends) of 2 episodes, then the final selection's 2 x 2
    assert info["progress"]["eval_frames"] == (4 * 2 + 2 * 2) * 50
    # the final-selection seeds replayed on the winner give what the final selection measured
    again = evaluate_agent(out, episodes=2, seed=900_002, workers=0, max_episode_steps=50)
    assert np.mean(again.returns) == pytest.approx(float(winner["final_mean"]))
    with pytest.raises(UserError, match=r"model_150\.zip is missing \(that check is not among the best kept"):
        load_agent(out, candidate=150)  # no check at 150 timesteps

    # Resumed for longer, the kept candidates follow the best checks and the final selection runs again.
    train_agent("ppo", out, wm_path, config=config, timesteps=400, device="cpu", progress_bar=False)
    checks = {int(row["timesteps"]): float(row["mean"]) for row in _episodes(out / "selection.csv")}
    top = sorted(checks, key=lambda t: -checks[t])[:2]
    assert sorted(p.name for p in (out / "candidates").iterdir()) == sorted(f"model_{t}.zip" for t in top)
    assert [int(row["timesteps"]) for row in _episodes(out / "final_selection.csv")] == top


def test_final_selection_on_a_run_resumed_without_candidates_leaves_out_the_checks_it_has_no_model_of(
    wm_path, tmp_path
):
    out = tmp_path / "ppo"
    plain = {**SB3_TEST_CONFIG, "batch_size": 20}
    train_agent("ppo", out, wm_path, config=plain, timesteps=200, device="cpu", progress_bar=False)
    assert not (out / "candidates").exists()
    # a folder from before the final selection existed: its agent.json has neither setting, so a resume may turn it on
    info = json.loads((out / "agent.json").read_text())
    del info["config"]["final_selection_episodes"], info["config"]["final_selection_top"]
    (out / "agent.json").write_text(json.dumps(info))
    # resumed with the final selection on: only the checks made from now on keep a model
    config = {**plain, "final_selection_episodes": 2, "final_selection_top": 4}
    with pytest.warns(UserWarning, match=r"the check at 100 timesteps kept no model in candidates/") as caught:
        train_agent("ppo", out, wm_path, config=config, timesteps=400, device="cpu", progress_bar=False)
    checks = {int(row["timesteps"]): float(row["mean"]) for row in _episodes(out / "selection.csv")}
    assert sorted(checks) == [100, 200, 300, 400]
    assert sum("kept no model" in str(warning.message) for warning in caught) == 2  # the checks at 100 and 200
    rows = _episodes(out / "final_selection.csv")
    assert sorted(int(row["timesteps"]) for row in rows) == [300, 400]
    winner = next(row for row in rows if row["chosen"] == "1")
    kept = out / "candidates" / f"model_{winner['timesteps']}.zip"
    assert (out / "best_model.zip").read_bytes() == kept.read_bytes()


def test_no_progress_termination_ends_a_standing_car():
    env = make_raw_env(max_episode_steps=200, no_progress_patience=30)
    env.reset(seed=0)
    rewards = []
    for _ in range(200):
        _, reward, terminated, truncated, info = env.step(np.zeros(3, np.float32))
        rewards.append(reward)
        if terminated or truncated:
            break
    # the start tile pays once, then 30 steps of -0.1 end it, well before the 200-step limit
    assert rewards[0] > 0 and len(rewards) == 31
    assert terminated and not truncated and info["no_progress"]
    penalised = make_raw_env(max_episode_steps=200, no_progress_patience=30, no_progress_penalty=50.0)
    penalised.reset(seed=0)
    last = [penalised.step(np.zeros(3, np.float32))[1] for _ in range(31)][-1]
    assert last == pytest.approx(rewards[-1] - 50.0)


def test_skipped_tile_penalty_charges_tiles_left_behind_at_the_end():
    from sb3_worldmodel.envs.shaping import skipped_tiles

    plain = make_raw_env(max_episode_steps=40)
    charged = make_raw_env(max_episode_steps=40, skipped_tile_penalty=5.0)
    assert isinstance(charged, SkippedTilePenalty)
    for env in (plain, charged):
        env.reset(seed=3)
    track = charged.unwrapped
    assert skipped_tiles(track) == 0  # the car starts on tiles 0 and 1
    rewards = {"plain": [], "charged": []}
    for step in range(40):
        if step == 20:  # as the contact listener marks tiles: 2..9 and 12..15 visited, 10 and 11 skipped
            for env in (plain, charged):
                for tile in env.unwrapped.road:
                    tile.road_visited = tile.road_visited or 2 <= tile.idx <= 15 and tile.idx not in (10, 11)
        results = [env.step(np.zeros(3, np.float32)) for env in (plain, charged)]
        rewards["plain"].append(results[0][1])
        rewards["charged"].append(results[1][1])
    assert results[1][3] and results[1][4]["skipped_tiles"] == 2 == skipped_tiles(track)
    assert rewards["charged"][:-1] == rewards["plain"][:-1]
    assert rewards["charged"][-1] == pytest.approx(rewards["plain"][-1] - 2 * 5.0)
    with pytest.raises(ValueError, match="penalty must be >= 0"):
        SkippedTilePenalty(plain, -1.0)


def test_skipped_tile_charge_at_the_skip_charges_where_the_tile_is_left_behind_and_pays_back():
    plain = make_raw_env(max_episode_steps=40)
    charged = make_raw_env(max_episode_steps=40, skipped_tile_penalty=5.0, skipped_tile_charge="skip")
    for env in (plain, charged):
        env.reset(seed=3)
    last_tile = len(charged.unwrapped.road) - 1
    marks = {  # step -> tiles the contact listener would mark visited before that step
        5: {last_tile},  # turned round at the start onto the last tile: not a skip of the whole track
        10: set(range(2, 16)) - {10, 11},  # tiles 10 and 11 left behind
        20: {10},  # back for one of them
    }
    gaps = []
    for step in range(40):
        for env in (plain, charged):
            for tile in env.unwrapped.road:
                if not tile.road_visited and tile.idx in marks.get(step, ()):
                    tile.road_visited = True
                    env.unwrapped.tile_visited_count += 1
        (_, plain_reward, *_), (_, reward, terminated, truncated, info) = (
            env.step(np.zeros(3, np.float32)) for env in (plain, charged)
        )
        gaps.append(reward - plain_reward)
    assert gaps[10] == pytest.approx(-2 * 5.0) and gaps[20] == pytest.approx(5.0)
    assert all(gap == pytest.approx(0.0) for step, gap in enumerate(gaps) if step not in (10, 20))
    assert truncated and info["skipped_tiles"] == 1
    with pytest.raises(ValueError, match="charge must be one of 'end', 'skip'"):
        SkippedTilePenalty(plain, 1.0, charge="later")
    with pytest.raises(UserError, match="config skipped_tile_charge: 'later' is not one of 'end', 'skip'"):
        SB3AgentConfig(skipped_tile_charge="later")


def test_ppo_best_levers_train_resume_and_leave_evaluation_alone(wm_path, tmp_path):
    tuned = load_config("ppo", "ppo_best")
    assert tuned.use_sde and not tuned.normalize_reward and tuned.lr_schedule == "linear" and tuned.no_progress_patience
    small = {"n_steps": 40, "batch_size": 40, "n_epochs": 2, "no_progress_patience": 10, "timesteps": 160}
    # ppo_best leaves reward normalisation off (results.md); on here, to test that resuming keeps its statistics
    small["normalize_reward"] = True
    config = dataclasses.replace(tuned, **SB3_TEST_CONFIG, **small)
    out = tmp_path / "ppo_best"
    train_agent("ppo", out, wm_path, config=config, device="cpu", progress_bar=False)
    assert (out / "vec_normalize.pkl").is_file()
    # training episodes end on no progress (the Brownian-free start of PPO rarely finds new tiles in 10 steps)
    lengths = [int(e["length"]) for e in _episodes(out / "episodes.csv")]
    assert lengths and max(lengths) < 50
    from stable_baselines3 import PPO

    model = PPO.load(out / "model.zip")
    assert model.use_sde and model.lr_schedule(0.5) == pytest.approx(1.5e-4)
    # Resuming restores the reward statistics (their count goes on from the saved run).
    from stable_baselines3.common.vec_env import VecNormalize

    def saved_count() -> float:
        env = make_training_env(dataclasses.replace(config, normalize_reward=False), wm_path, 0)
        count = VecNormalize.load(str(out / "vec_normalize.pkl"), env).ret_rms.count
        env.close()
        return count

    before = saved_count()
    longer = dataclasses.replace(config, timesteps=240)
    train_agent("ppo", out, wm_path, config=longer, device="cpu", progress_bar=False)
    assert saved_count() > before + 79  # 80 more steps on top of the saved statistics
    # Selection and evaluation play CarRacing's own episodes: no early end.
    result = evaluate_agent(out, episodes=1, workers=0, max_episode_steps=50)
    assert result.lengths[0] == 50


def test_normalize_obs_scales_z_h_alike_in_training_selection_and_acting(wm_path, tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from sb3_worldmodel.agents.normalization import ObservationStats

    config = {**SB3_TEST_CONFIG, "n_steps": 40, "batch_size": 40, "n_epochs": 1, "normalize_obs": True}
    out = tmp_path / "ppo_norm"
    train_agent("ppo", out, wm_path, config=config, timesteps=160, device="cpu", progress_bar=False)
    last, best = (ObservationStats.load(out / name, (288,)) for name in ("obs_stats.npz", "best_obs_stats.npz"))
    assert last.clip == 10.0 and np.all(last.var > 0)

    def saved_rms():
        env = make_training_env(PPOConfig(n_envs=1), wm_path, 0)
        rms = VecNormalize.load(str(out / "vec_normalize.pkl"), env).obs_rms
        env.close()
        return rms

    np.testing.assert_allclose(last.mean, saved_rms().mean)  # the .npz holds what training used
    count = saved_rms().count

    obs = np.random.default_rng(0).normal(scale=0.3, size=(5, 288)).astype(np.float32)
    for which, stats in (("best", best), ("last", last)):
        agent = load_agent(out, which=which)
        model = PPO.load(out / ("best_model.zip" if which == "best" else "model.zip"), device="cpu")
        acted = agent.predict(obs)[0]
        np.testing.assert_array_equal(acted, model.predict(stats.normalize(obs), deterministic=True)[0])
        assert not np.array_equal(acted, model.predict(obs, deterministic=True)[0])
    # resuming goes on from the saved statistics
    train_agent("ppo", out, wm_path, config={**config, "timesteps": 240}, device="cpu", progress_bar=False)
    assert saved_rms().count > count + 79
    assert len(evaluate_agent(out, episodes=1, workers=0, max_episode_steps=20).returns) == 1
    # without its statistics the run cannot resume: the policy reads scaled observations
    longer = {**config, "timesteps": 320}
    saved = (out / "vec_normalize.pkl").read_bytes()
    (out / "vec_normalize.pkl").write_bytes(saved[:100])
    with pytest.raises(UserError, match=r"vec_normalize.pkl': unreadable .*start the run afresh"):
        train_agent("ppo", out, wm_path, config=longer, device="cpu", progress_bar=False)
    (out / "vec_normalize.pkl").unlink()
    with pytest.raises(UserError, match="vec_normalize.pkl': missing, and the policy was trained on"):
        train_agent("ppo", out, wm_path, config=longer, device="cpu", progress_bar=False)

    ObservationStats(best.mean[:10], best.var[:10], 10.0, 1e-8).save(out / "best_obs_stats.npz")
    with pytest.raises(UserError, match=r"mean \(10,\) and var \(10,\), for observations of shape \(288,\)"):
        load_agent(out)
    (out / "best_obs_stats.npz").unlink()
    with pytest.raises(UserError, match="best_obs_stats.npz is missing"):
        load_agent(out)
    (out / "obs_stats.npz").write_bytes(b"not an npz")
    with pytest.raises(UserError, match="obs_stats.npz': unreadable"):
        load_agent(out, which="last")
    with pytest.raises(UserError, match="normalize_obs: only for"):
        make_training_env(PPOConfig(normalize_obs=True), None, 0)


def test_action_repeat_steps_the_env_k_times_and_sums_the_rewards(wm_path):
    from sb3_worldmodel.envs import ActionRepeat
    from sb3_worldmodel.wrappers import WorldModelObsWrapper

    action = np.array([0.3, 0.5, 0.0], np.float32)
    single = WorldModelObsWrapper(make_raw_env(max_episode_steps=7), wm_path)
    single.reset(seed=4)
    steps = [single.step(action) for _ in range(7)]
    repeated = ActionRepeat(WorldModelObsWrapper(make_raw_env(max_episode_steps=7), wm_path), 3)
    repeated.reset(seed=4)
    outcomes = [repeated.step(action) for _ in range(3)]  # 3 + 3 frames, then 1 before the 7-frame limit
    assert [o[4]["frames"] for o in outcomes] == [3, 3, 1] and outcomes[-1][3] and not outcomes[1][3]
    for (obs, reward, *_), end in zip(outcomes, (3, 6, 7), strict=True):
        np.testing.assert_array_equal(obs, steps[end - 1][0])  # the world model read every frame
        assert reward == pytest.approx(sum(float(r) for _, r, *_ in steps[end - 3 if end < 7 else 6 : end]))


def test_ppo_with_action_repeat_trains_counts_frames_and_evaluates_with_it(wm_path, tmp_path):
    out = tmp_path / "ppo_repeat"
    config = {**SB3_TEST_CONFIG, "n_steps": 30, "batch_size": 30, "timesteps": 60, "eval_every": 60}
    train_agent("ppo", out, wm_path, config={**config, "action_repeat": 2}, device="cpu", progress_bar=False)
    info = json.loads((out / "agent.json").read_text())
    assert info["action_repeat"] == 2 and info["progress"]["timesteps"] == 60
    assert info["progress"]["train_frames"] == 120  # 60 decisions of 2 frames (50-frame episodes: no repeat cut)
    assert info["env_frames"] == 120 + info["progress"]["eval_frames"]
    assert [int(e["length"]) for e in _episodes(out / "episodes.csv")] == [50] * 2  # Monitor counts frames
    result = evaluate_agent(out, episodes=1, workers=0, max_episode_steps=51)
    assert result.lengths[0] == 51  # frames: 25 repeats of 2, then 1 before the limit
    assert load_agent(out).make_env().__class__.__name__ == "ActionRepeat"


def test_ppo_target_kl_cuts_an_updates_epochs(wm_path, tmp_path):
    from stable_baselines3 import PPO

    config = {**SB3_TEST_CONFIG, "n_steps": 20, "batch_size": 10, "n_epochs": 3, "learning_rate": 1e-3}
    epochs_run = {}
    for target_kl in (None, 1e-12):
        out = tmp_path / str(target_kl)
        train_agent(
            "ppo",
            out,
            wm_path,
            config={**config, "target_kl": target_kl},
            timesteps=80,
            device="cpu",
            progress_bar=False,
        )
        model = PPO.load(out / "model.zip")
        assert model.target_kl == target_kl
        epochs_run[target_kl] = model._n_updates  # SB3 counts the epochs each update actually ran
    # 2 updates of 40 steps: all 3 epochs each, or one, since after its first gradient step any KL passes 1.5e-12
    assert epochs_run == {None: 6, 1e-12: 2}
    with pytest.raises(UserError, match="target_kl"):
        PPOConfig(target_kl=0.0)


def test_ppo_squash_output_keeps_its_mean_actions_inside_the_box(wm_path, tmp_path):
    config = {**SB3_TEST_CONFIG, "n_steps": 20, "batch_size": 10, "use_sde": True}
    for squash in (False, True):
        out = tmp_path / str(squash)
        train_agent(
            "ppo",
            out,
            wm_path,
            config={**config, "squash_output": squash, "action_map": "clip_brake"},
            timesteps=40,
            device="cpu",
            progress_bar=False,
        )
        agent = load_agent(out, which="last")
        assert agent.policy.policy.squash_output == squash
        observations = np.random.default_rng(0).normal(0.0, 1000.0, (64, 288)).astype(np.float32)
        with torch.no_grad():
            means = agent.policy.policy._predict(torch.as_tensor(observations), deterministic=True).numpy()
        # tanh bounds the mean; unsquashed, the box only clips it (large inputs push it out after 40 steps of training)
        assert (np.abs(means) <= 1.0).all() if squash else (np.abs(means) > 1.0).any()
        actions, _ = agent.predict(observations)
        assert (np.abs(actions) <= 1.0).all()
    with pytest.raises(UserError, match="squash_output: needs use_sde"):
        PPOConfig(squash_output=True)


def _acting_load_equals_sb3s_own(agent_dir, observations: np.ndarray, monkeypatch) -> None:
    """load_agent with unpickling refused acts exactly as the model SB3's own load (which unpickles) rebuilds."""
    import cloudpickle

    from sb3_worldmodel.agents.algorithms import SB3_ALGORITHMS
    from sb3_worldmodel.agents.folder import read_agent_info
    from sb3_worldmodel.files import resolve_path

    folder = resolve_path(agent_dir)
    info = read_agent_info(folder)
    own = SB3_ALGORITHMS[info["algo"]].sb3_class.load(folder / info["files"]["best"], device="cpu")

    def refuse(*args, **kwargs):
        raise AssertionError("unpickled while loading an agent to act")

    with monkeypatch.context() as blocked:
        blocked.setattr(cloudpickle, "loads", refuse)
        agent = load_agent(agent_dir)
    assert agent.normalize is None  # SB3's own model would need the same observation scaling
    np.testing.assert_array_equal(agent.predict(observations)[0], own.predict(observations, deterministic=True)[0])


@pytest.mark.parametrize(
    ("algo", "pixels"),
    [("ppo", False), ("ddpg", False), ("sac", False), ("tqc", False), ("crossq", False), ("ppo", True)],
)
def test_loading_an_agent_to_act_unpickles_nothing_and_equals_sb3s_load(algo, pixels, wm_path, tmp_path, monkeypatch):
    out = tmp_path / algo
    config = {**SB3_TEST_CONFIG, "eval_episodes": 1, "max_episode_steps": 20}
    if algo != "ppo":
        config["learning_starts"] = 10
    else:
        config.update(lr_schedule="linear", use_sde=True)
    source = {"pixels": True} if pixels else {"world_model": wm_path}
    train_agent(algo, out, **source, config=config, timesteps=40, device="cpu", progress_bar=False)
    env = load_agent(out).make_env(max_episode_steps=5)
    observations = np.stack([env.reset(seed=seed)[0] for seed in range(4)])
    env.close()
    _acting_load_equals_sb3s_own(out, observations, monkeypatch)


def test_shipped_sb3_agents_load_to_act_without_unpickling(monkeypatch):
    from sb3_worldmodel.files import pretrained_dir

    shipped = sorted(p.parent.name for p in pretrained_dir().glob("*/best_model.zip"))
    if not shipped:
        pytest.skip("no SB3 agents shipped")
    observations = np.random.default_rng(0).normal(0.0, 1.0, (16, 288)).astype(np.float32)
    for name in shipped:
        _acting_load_equals_sb3s_own(f"pretrained:{name}", observations, monkeypatch)


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_dropping_optimizer_state_keeps_the_policy_and_shrinks_the_file(algo, wm_path, tmp_path):
    from sb3_worldmodel.agents.algorithms import SB3_ALGORITHMS
    from sb3_worldmodel.agents.registry import drop_optimizer_state

    out = tmp_path / algo
    config = {**SB3_TEST_CONFIG, "eval_episodes": 1, "max_episode_steps": 20}
    if algo != "ppo":
        config["learning_starts"] = 10
    train_agent(algo, out, world_model=wm_path, config=config, timesteps=40, device="cpu", progress_bar=False)
    before = load_agent(out)
    size = (out / "best_model.zip").stat().st_size
    saved = drop_optimizer_state(out / "best_model.zip")
    assert saved > 0 and (out / "best_model.zip").stat().st_size == size - saved
    after = load_agent(out)
    obs = np.random.default_rng(0).normal(size=(3, 288)).astype(np.float32)
    np.testing.assert_array_equal(after.predict(obs)[0], before.predict(obs)[0])
    model = SB3_ALGORITHMS[algo].sb3_class.load(out / "best_model.zip", device="cpu")
    optimizers = [model.policy.optimizer] if algo == "ppo" else [model.actor.optimizer, model.critic.optimizer]
    assert all(not optimizer.state for optimizer in optimizers)  # Adam starts afresh from here
    eps = 1e-5 if algo == "ppo" else 1e-8  # SB3's own choice for each policy, kept beside fused_adam
    assert all(optimizer.defaults["fused"] and optimizer.defaults["eps"] == eps for optimizer in optimizers)
    assert optimizers[0].param_groups[0]["lr"] > 0
    (out / "not_a_model.zip").write_text("text")
    with pytest.raises(UserError, match="not_a_model.zip': not a readable SB3 model file"):
        drop_optimizer_state(out / "not_a_model.zip")
    assert (out / "not_a_model.zip").read_text() == "text"


def test_fused_adam_is_a_setting_of_every_sb3_algorithm():
    from types import SimpleNamespace

    from gymnasium import spaces

    from sb3_worldmodel.agents.algorithms import SB3_ALGORITHMS

    env = SimpleNamespace(action_space=spaces.Box(-1, 1, (3,)), observation_space=spaces.Box(-1, 1, (288,)))
    for algo, entry in SB3_ALGORITHMS.items():
        eps = {"eps": 1e-5 if algo == "ppo" else 1e-8}
        if algo == "crossq":
            eps["betas"] = (0.5, 0.999)  # CrossQ's own Adam, which sb3-contrib only fills in when given no kwargs
        for fused, expected in ((True, {**eps, "fused": True}), (False, eps)):
            kwargs = entry.make_kwargs(load_config(algo, {"fused_adam": fused}), env, False)
            assert kwargs["policy_kwargs"]["optimizer_kwargs"] == expected, (algo, fused)


def test_ddpg_on_world_model_has_the_paper_networks_and_evaluates(wm_path, tmp_path):
    out = tmp_path / "ddpg"
    config = {**SB3_TEST_CONFIG, "learning_starts": 50}
    train_agent("ddpg", out, wm_path, config=config, timesteps=150, device="cpu", progress_bar=False)
    agent = load_agent(out, which="last")
    policy = agent.policy.policy
    assert isinstance(policy.actor, GaussianActor) and isinstance(policy.critic, ActionEmbeddingCritic)
    assert policy.critic.n_critics == 1 and policy.critic.action_net0[0].out_features == 512
    assert policy.critic.qf0[0][0].in_features == 512 + 512
    from stable_baselines3 import DDPG

    assert DDPG.load(out / "model.zip").action_noise is not None  # kept for resuming; acting leaves it out

    obs = torch.as_tensor(np.random.default_rng(0).normal(size=(4, 288)), dtype=torch.float32)
    torch.manual_seed(0)
    sampled = policy.actor(obs, deterministic=False)
    mean = policy.actor(obs, deterministic=True)
    assert not torch.equal(sampled, mean) and torch.equal(mean, policy.actor(obs, deterministic=True))

    result = evaluate_agent(out, episodes=2, workers=0, max_episode_steps=50)
    assert len(result.returns) == 2 and isinstance(DDPGConfig(), DDPGConfig)


def test_pixel_ppo_trains_and_evaluates(tmp_path):
    out = tmp_path / "ppo-pixels"
    config = {**SB3_TEST_CONFIG, "eval_every": 40, "batch_size": 10}
    train_agent("ppo", out, pixels=True, config=config, timesteps=80, device="cpu", progress_bar=False)
    info = json.loads((out / "agent.json").read_text())
    assert info["obs"] == "pixels" and info["world_model"] is None and info["pixels"]["frame_stack"] == 2
    agent = load_agent(out)
    assert agent.policy.observation_space.shape == (2, 64, 64)
    convs = [m for m in agent.policy.policy.pi_features_extractor.cnn if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [32, 64, 128, 256]
    result = evaluate_agent(out, episodes=1, workers=0, max_episode_steps=30)
    assert result.lengths == [30]


def test_training_input_errors(wm_path, tmp_path):
    with pytest.raises(UserError, match="^world_model or pixels: give one, not both or neither$"):
        train_agent("ppo", tmp_path / "a")
    with pytest.raises(UserError, match="^world_model or pixels: give one, not both or neither$"):
        train_agent("ppo", tmp_path / "a", wm_path, pixels=True)
    with pytest.raises(UserError, match="no such file"):
        train_agent("ppo", tmp_path / "a", tmp_path / "missing.pt")
    with pytest.raises(UserError, match="unknown algorithm"):
        train_agent("a2c", tmp_path / "a", wm_path)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "something").write_text("x")
    not_empty = r"^out_dir '.*full': folder is not empty and holds no agent.json; choose another out_dir$"
    with pytest.raises(UserError, match=not_empty):
        train_agent("ppo", tmp_path / "full", wm_path, config=SB3_TEST_CONFIG)


@pytest.mark.parametrize(
    ("algo", "use_sde", "target_entropy", "n_steps"),
    [("sac", False, -6.0, 3), ("tqc", True, None, 1), ("crossq", False, None, 3)],
)
def test_off_policy_algorithms_use_the_features_layer_and_evaluate(
    algo, use_sde, target_entropy, n_steps, wm_path, tmp_path
):
    from stable_baselines3.common.buffers import NStepReplayBuffer

    from sb3_worldmodel.agents import WorldModelExtractor
    from sb3_worldmodel.agents.registry import SB3_ALGORITHMS

    out = tmp_path / algo
    config = {**SB3_TEST_CONFIG, "learning_starts": 50, "batch_size": 16, "buffer_size": 1000, "use_sde": use_sde}
    config.update(target_entropy=target_entropy, n_steps=n_steps)
    train_agent(algo, out, wm_path, config=config, timesteps=120, device="cpu", progress_bar=False)
    # None is SB3's "auto": minus CarRacing's 3 action dimensions
    trained = SB3_ALGORITHMS[algo].sb3_class.load(out / "model.zip", device="cpu")
    assert float(trained.target_entropy) == (-3.0 if target_entropy is None else target_entropy)
    # n-step returns are SB3's own: its NStepReplayBuffer, which hands the critics gamma^k discounts
    assert trained.n_steps == n_steps and isinstance(trained.replay_buffer, NStepReplayBuffer) == (n_steps > 1)
    agent = load_agent(out, which="last")  # acting objects rebuilt from the config: gSDE's actor has other layers
    assert type(agent.policy) is SB3_ALGORITHMS[algo].sb3_class and agent.policy.policy.actor.use_sde == use_sde
    extractor = agent.policy.policy.actor.features_extractor
    assert isinstance(extractor, WorldModelExtractor) and extractor.features_dim == 512
    if algo == "tqc":
        assert agent.policy.policy.critic.n_quantiles == 25
    result = evaluate_agent(out, episodes=2, workers=0, max_episode_steps=50)
    assert len(result.returns) == 2 and all(length == 50 for length in result.lengths)
    with pytest.raises(UserError, match="ent_coef must be"):
        load_config(algo, {"ent_coef": "lots"})
    with pytest.raises(UserError, match="target_entropy: needs a learnt ent_coef"):
        load_config(algo, {"ent_coef": "0.1", "target_entropy": -6.0})
    with pytest.raises(UserError, match="n_steps"):
        load_config(algo, {"n_steps": 0})


def test_crossq_has_no_target_critics_and_acts_with_its_normalisation_statistics_frozen(wm_path, tmp_path):
    from sb3_contrib.common.torch_layers import BatchRenorm1d

    out = tmp_path / "crossq"
    config = {**SB3_TEST_CONFIG, "learning_starts": 50, "batch_size": 16, "buffer_size": 1000, "qf_arch": [32, 32]}
    train_agent("crossq", out, wm_path, config=config, timesteps=120, device="cpu", progress_bar=False)
    agent = load_agent(out, which="last")
    model = agent.policy
    assert not hasattr(model, "critic_target") and model.policy_delay == 3
    assert any(isinstance(layer, BatchRenorm1d) for layer in model.critic.modules())
    optimizers = (model.actor.optimizer, model.critic.optimizer)
    assert all(optimizer.defaults["betas"] == (0.5, 0.999) for optimizer in optimizers)
    statistics = {name: value.clone() for name, value in model.policy.named_buffers()}
    # learnt in training and saved with the model
    assert any(name.endswith("ra_mean") and value.abs().sum() > 0 for name, value in statistics.items())
    # the loaded agent itself plays (in this process), then acts on a batch: neither moves the statistics
    first = evaluate_agent(agent, episodes=1, workers=0, max_episode_steps=30).returns
    agent.predict(np.random.default_rng(0).normal(size=(4, 288)).astype(np.float32))
    after = dict(model.policy.named_buffers())
    assert all(torch.equal(value, after[name]) for name, value in statistics.items())
    np.testing.assert_array_equal(first, evaluate_agent(agent, episodes=1, workers=0, max_episode_steps=30).returns)


def test_a_resumed_crossq_run_keeps_counting_its_normalisation_steps(wm_path, tmp_path):
    # batch renormalisation leaves its warm-up after a number of steps that its layers count in buffers: a resume
    # that rebuilt them would restart the warm-up
    config = {**SB3_TEST_CONFIG, "learning_starts": 20, "batch_size": 16, "buffer_size": 1000, "qf_arch": [32, 32]}
    config |= {"save_replay_buffer": True, "eval_every": 40}
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    train_agent("crossq", whole, wm_path, config=config, timesteps=80, device="cpu", progress_bar=False)
    train_agent("crossq", resumed, wm_path, config=config, timesteps=40, device="cpu", progress_bar=False)
    halfway = _normalisation_steps(resumed)
    train_agent("crossq", resumed, wm_path, config=config, timesteps=80, device="cpu", progress_bar=False)
    at_the_end = _normalisation_steps(resumed)
    assert halfway and all(0 < before < after for before, after in zip(halfway, at_the_end, strict=True))
    assert at_the_end == _normalisation_steps(whole)


def _normalisation_steps(out: Path) -> list[int]:
    buffers = load_agent(out, which="last").policy.policy.named_buffers()
    return [int(value) for name, value in buffers if name.endswith(".steps")]


def test_off_policy_run_resumes_with_its_saved_replay_buffer(wm_path, tmp_path):
    from stable_baselines3.common.save_util import load_from_pkl

    out = tmp_path / "sac"
    config = {**SB3_TEST_CONFIG, "learning_starts": 20, "batch_size": 16, "buffer_size": 1000, "eval_every": 40}
    config["save_replay_buffer"] = True
    train_agent("sac", out, wm_path, config=config, timesteps=40, device="cpu", progress_bar=False)
    assert load_from_pkl(out / "replay_buffer.pkl").pos == 20  # 40 steps of 2 envs: 20 rows of 2 transitions
    train_agent("sac", out, wm_path, config=config, timesteps=80, device="cpu", progress_bar=False)
    buffer = load_from_pkl(out / "replay_buffer.pkl")
    assert buffer.pos == 40, "the resumed run started from an empty buffer"
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]
    damages = (("replay_buffer.pkl", "resume with an empty replay buffer"), ("model.zip", "start the run afresh"))
    for damaged, advice in damages:
        kept = (out / damaged).read_bytes()
        (out / damaged).write_bytes(kept[: len(kept) // 2])
        with pytest.raises(UserError, match=f"checkpoint '.*{damaged}': unreadable .*delete it to {advice}"):
            train_agent("sac", out, wm_path, config=config, timesteps=120, device="cpu", progress_bar=False)
        (out / damaged).write_bytes(kept)


def test_how_often_the_checks_run_leaves_the_training_run_alone(wm_path, tmp_path):
    # so a run that checks more often is the same run with more checks: its selection alone differs
    config = {**SB3_TEST_CONFIG, "learning_starts": 20, "batch_size": 16, "buffer_size": 1000, "n_steps": 3}
    for every in (40, 120):
        out = tmp_path / f"every_{every}"
        config["eval_every"] = every
        train_agent("sac", out, wm_path, config=config, timesteps=120, device="cpu", progress_bar=False)
    often, rarely = (
        [{key: value for key, value in row.items() if key != "seconds"} for row in _episodes(out)]
        for out in (tmp_path / "every_40" / "episodes.csv", tmp_path / "every_120" / "episodes.csv")
    )  # all but the wall time
    assert len(often) >= 2 and set(often[0]) == {"timesteps", "env", "return", "length"} and often == rarely
    assert len(_episodes(tmp_path / "every_40" / "selection.csv")) == 3
    weights = []
    for every in (40, 120):
        with zipfile.ZipFile(tmp_path / f"every_{every}" / "model.zip") as model:
            weights.append(model.read("policy.pth"))
    assert weights[0] == weights[1]


def test_an_agent_that_acts_by_sampling_is_selected_and_evaluated_by_sampling(wm_path, tmp_path):
    out = tmp_path / "sac"
    config = {**SB3_TEST_CONFIG, "learning_starts": 20, "batch_size": 16, "buffer_size": 1000, "eval_every": 40}
    config.update(deterministic=False, final_selection_episodes=2, final_selection_top=1, max_episode_steps=200)
    train_agent("sac", out, wm_path, config=config, timesteps=80, device="cpu", progress_bar=False)
    on_selection = {"seeds": [900_000, 900_001], "which": "last", "workers": 0, "max_episode_steps": 200}
    last_check = float(_episodes(out / "selection.csv")[-1]["mean"])
    sampled = evaluate_agent(out, deterministic=False, **on_selection)
    mean_action = evaluate_agent(out, deterministic=True, **on_selection)
    assert np.mean(sampled.returns) == pytest.approx(last_check) != pytest.approx(np.mean(mean_action.returns))
    final = _episodes(out / "final_selection.csv")[0]
    again = evaluate_agent(out, seeds=[900_002, 900_003], workers=0, deterministic=False, max_episode_steps=200)
    assert np.mean(again.returns) == pytest.approx(float(final["final_mean"]))

    # evaluate acts as the agent was selected unless told otherwise
    default = evaluate_agent(out, **on_selection)
    assert default.returns == sampled.returns and not default.deterministic and not load_agent(out).deterministic
    trace = tmp_path / "trace.csv"
    for acting, result in ((None, sampled), (True, mean_action)):  # and so does play
        played = play(out, seed=900_000, which="last", max_episode_steps=200, trace=trace, deterministic=acting)
        assert played.episode_return == pytest.approx(result.returns[0])
        trace.unlink()
    # and so does collect: its rollout of a seed is the best model's evaluation episode of that seed
    from sb3_worldmodel.data.collect import CollectConfig, collect_rollouts
    from sb3_worldmodel.data.rollouts import Rollout, rollout_name

    collected = {}
    for acting in (None, True):
        episode = evaluate_agent(out, seeds=[900_000], workers=0, deterministic=acting, max_episode_steps=200)
        folder = tmp_path / f"rollouts_{acting}"
        config = CollectConfig(str(folder), 1, 1, str(out), seed=900_000, max_steps=200, progress=False)
        collect_rollouts(dataclasses.replace(config, deterministic=acting), load_policy=load_agent)
        collected[acting] = Rollout.load(folder / rollout_name(900_000))
        assert float(collected[acting].rewards.sum()) == pytest.approx(episode.returns[0], abs=1e-3)
    assert not np.array_equal(collected[None].actions, collected[True].actions)
    again_by_mean = dataclasses.replace(config, out=str(tmp_path / "rollouts_None"), deterministic=True)
    with pytest.raises(UserError, match="was collected with deterministic False, this run asks for True"):
        collect_rollouts(again_by_mean, load_policy=load_agent)
    # an agent folder from before the setting acts with its mean action
    info = json.loads((out / "agent.json").read_text())
    del info["config"]["deterministic"]
    (out / "agent.json").write_text(json.dumps(info))
    older = evaluate_agent(out, **on_selection)
    assert older.returns == mean_action.returns and older.deterministic


def test_clip_brake_actions_map_the_agent_box_to_car_racing():
    from sb3_worldmodel.envs import clip_brake_actions

    agent = np.array([[0.0, 0.0, 0.0], [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [0.5, 0.2, 0.6], [2.0, 3.0, -4.0]])
    np.testing.assert_allclose(
        clip_brake_actions(agent.copy()),
        [[0.0, 0.5, 0.0], [-1.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.6, 0.6], [1.0, 1.0, 0.0]],
    )
    with pytest.raises(UserError, match="action_map: 'squash' is not one of 'env', 'clip_brake', 'no_brake'"):
        load_config("sac", None, action_map="squash")


def test_no_brake_actions_map_steer_and_gas_and_never_brake():
    from sb3_worldmodel.envs import no_brake_actions

    agent = np.array([[0.0, 0.0], [-1.0, -1.0], [1.0, 1.0], [0.5, 0.2], [2.0, -3.0]], np.float32)
    mapped = no_brake_actions(agent)
    np.testing.assert_allclose(mapped, [[0.0, 0.5, 0.0], [-1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.5, 0.6, 0.0], [1, 0, 0]])
    assert mapped.dtype == np.float32 and no_brake_actions(agent[0]).shape == (3,)


@pytest.mark.parametrize("action_map", ["clip_brake", "no_brake"])
def test_mapped_training_env_feeds_the_world_model_car_racing_actions(action_map, wm_path):
    """The batched training path and the agent's own wrappers see the same frames and h for the same actions."""
    from sb3_worldmodel.envs import map_actions
    from sb3_worldmodel.wrappers import WorldModelObsWrapper

    config = load_config("sac", None, n_envs=1, vec_env="dummy", max_episode_steps=30, action_map=action_map)
    venv = make_training_env(config, wm_path, seed=7)
    single = map_actions(WorldModelObsWrapper(make_raw_env(max_episode_steps=30), wm_path), action_map)
    direct = WorldModelObsWrapper(make_raw_env(max_episode_steps=30), wm_path)
    dims = 3 if action_map == "clip_brake" else 2
    assert venv.action_space == single.action_space == gym.spaces.Box(-1.0, 1.0, (dims,), np.float32)
    first = venv.reset()[0]
    np.testing.assert_allclose(single.reset(seed=7)[0], first, atol=1e-5)
    np.testing.assert_allclose(direct.reset(seed=7)[0], first, atol=1e-5)
    rng = np.random.default_rng(0)
    for _ in range(12):
        action = rng.uniform(-1, 1, dims).astype(np.float32)
        brake = max(action[2], 0.0) if dims == 3 else 0.0
        env_action = np.array([action[0], (action[1] + 1) / 2, brake], np.float32)
        batched = venv.step(action[None])[0][0]
        wrapped = single.step(action)[0]
        by_hand = direct.step(env_action)[0]
        np.testing.assert_allclose(batched, wrapped, atol=1e-5)
        np.testing.assert_allclose(wrapped, by_hand, atol=1e-5)
    venv.close()


@pytest.mark.parametrize(
    ("algo", "name", "sac_name", "own"),
    [
        ("tqc", "tqc_best", "ablations/sac_tuned", {}),
        ("crossq", "crossq_best", "ablations/sac_nstep3", {"policy_delay": 1}),
    ],
)
def test_a_recipe_for_another_algorithm_keeps_every_setting_of_its_sac_recipe(algo, name, sac_name, own):
    """tqc_best is sac_tuned with distributional critics; crossq_best is sac_nstep3 without target critics, its
    actor updated at every gradient step as SAC's is."""
    sac, other = load_config("sac", sac_name), load_config(algo, name)
    shared = {f.name for f in dataclasses.fields(sac)} & {f.name for f in dataclasses.fields(other)}
    differing = {setting for setting in shared if getattr(sac, setting) != getattr(other, setting)}
    assert not differing, f"{name} drifted from {sac_name} in {sorted(differing)}"
    assert other == load_config(algo, {**{setting: getattr(sac, setting) for setting in shared}, **own})


def test_sac_repeat2_is_sac_tuned_with_each_action_held_for_two_frames():
    tuned, repeat2 = load_config("sac", "ablations/sac_tuned"), load_config("sac", "ablations/sac_repeat2")
    assert repeat2 == dataclasses.replace(tuned, action_repeat=2, timesteps=100_000), "drifted from sac_tuned"


def test_sac_nstep3_is_sac_repeat2_with_three_step_returns_for_longer():
    repeat2, nstep3 = load_config("sac", "ablations/sac_repeat2"), load_config("sac", "ablations/sac_nstep3")
    assert nstep3 == dataclasses.replace(repeat2, n_steps=3, timesteps=150_000), "drifted from sac_repeat2"


def test_sac_sampled_is_sac_nstep3_acting_by_sampling():
    nstep3, sampled = load_config("sac", "ablations/sac_nstep3"), load_config("sac", "ablations/sac_sampled")
    assert sampled == dataclasses.replace(nstep3, deterministic=False), "drifted from sac_nstep3"


def test_a_renamed_config_loads_its_new_settings_with_a_warning_and_a_removed_one_says_why():
    with pytest.warns(FutureWarning, match="config 'sac_tiles' is now 'sac_best'"):
        assert load_config("sac", "sac_tiles") == load_config("sac", "sac_best")
    with pytest.warns(FutureWarning, match="config 'sac_nstep3' is now 'ablations/sac_nstep3'"):
        assert load_config("sac", "sac_nstep3") == load_config("sac", "ablations/sac_nstep3")
    with pytest.raises(UserError, match="config 'tqc': no longer shipped; it restated tqc's defaults"):
        load_config("tqc", "tqc")


def test_sac_best_is_sac_sampled_charging_skipped_tiles_at_the_skip():
    sampled, tiles = load_config("sac", "ablations/sac_sampled"), load_config("sac", "sac_best")
    expected = dataclasses.replace(sampled, skipped_tile_penalty=10.0, skipped_tile_charge="skip")
    assert tiles == expected, "drifted from sac_sampled (pretrained:sac-wm2-quick was trained with these settings)"


def test_sac_tuned_with_clip_brake_records_it_and_evaluates_through_it(wm_path, tmp_path):
    tuned = load_config("sac", "ablations/sac_tuned")
    assert tuned.action_map == "clip_brake" and tuned.no_progress_penalty > 0 and tuned.gradient_steps == 2
    out = tmp_path / "sac_clip_brake"
    small = {"timesteps": 60, "eval_every": 60, "learning_starts": 10, "batch_size": 16}
    config = dataclasses.replace(tuned, **{**SB3_TEST_CONFIG, **small})
    train_agent("sac", out, wm_path, config=config, device="cpu", progress_bar=False)
    info = json.loads((out / "agent.json").read_text())
    assert info["action_map"] == "clip_brake"
    agent = load_agent(out)
    assert agent.make_env().__class__.__name__ == "ClipBrakeActions"
    assert agent.policy.action_space.low.tolist() == [-1.0, -1.0, -1.0]
    result = evaluate_agent(out, episodes=1, workers=0, max_episode_steps=20)
    assert result.lengths[0] == 20


def test_a_no_brake_agent_acts_in_two_dimensions_and_never_brakes(wm_path, tmp_path):
    from sb3_worldmodel.play import play

    out = tmp_path / "sac_no_brake"
    config = {**SB3_TEST_CONFIG, "timesteps": 60, "eval_every": 60, "learning_starts": 10, "batch_size": 16}
    train_agent("sac", out, wm_path, config={**config, "action_map": "no_brake"}, device="cpu", progress_bar=False)
    assert json.loads((out / "agent.json").read_text())["action_map"] == "no_brake"
    agent = load_agent(out)
    assert agent.make_env().__class__.__name__ == "NoBrakeActions" and agent.policy.action_space.shape == (2,)
    result = play(agent, trace=tmp_path / "trace.csv", max_episode_steps=20)
    with open(tmp_path / "trace.csv", newline="") as file:
        brake = [float(row["brake"]) for row in csv.DictReader(file)]
    assert len(brake) == result.length == 20 and brake == [0.0] * 20
    assert result.episode_return == pytest.approx(
        evaluate_agent(out, seeds=[result.seed], workers=0, max_episode_steps=20).returns[0]
    )
