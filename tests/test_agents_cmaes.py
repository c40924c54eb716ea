"""The linear controller and its CMA-ES training: parameters, squashing, parallel and resumed runs."""

from __future__ import annotations

import csv
import json
import pickle

import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_worldmodel import cli
from sb3_worldmodel.agents import (
    SEED_LIMIT,
    TRAIN_SEED_BASE,
    LinearController,
    generation_seeds,
    squash_actions,
    train_agent,
)
from sb3_worldmodel.envs import make_raw_env
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.evaluate import evaluate_agent
from sb3_worldmodel.wrappers import WorldModelObsWrapper

# Short episodes and a wide search (so that candidates differ even on an untrained world model).
CMAES_TEST_CONFIG = {"max_episode_steps": 50, "eval_episodes": 2, "eval_every": 1, "sigma0": 1.0, "popsize": 4}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_parameters_and_squashing():
    assert LinearController.n_params(288, 3) == 867
    params = np.random.default_rng(0).normal(size=867)
    controller = LinearController.from_params(params)
    np.testing.assert_array_equal(controller.params, params)
    assert controller.weight.shape == (3, 288) and controller.bias.shape == (3,)

    raw = np.array([[-50.0, -50.0, -50.0], [0.0, 0.0, 0.0], [50.0, 50.0, 50.0]])
    np.testing.assert_allclose(squash_actions(raw, "affine"), [[-1, 0, 0], [0, 0.5, 0.5], [1, 1, 1]])
    # World Models' squashing (the default): the brake is off over half its range, and at W = 0
    np.testing.assert_allclose(squash_actions(raw), [[-1, 0, 0], [0, 0.5, 0], [1, 1, 1]])
    with pytest.raises(UserError, match="squash: 'tanh' is not one of"):
        squash_actions(raw, "tanh")

    obs = np.random.default_rng(1).normal(size=(5, 288)).astype(np.float32)
    actions, state = controller.predict(obs, deterministic=True)
    assert state is None and actions.shape == (5, 3) and actions.dtype == np.float32
    single, _ = controller.predict(obs[0])
    np.testing.assert_array_equal(single, actions[0])
    assert np.all(actions[:, 0] >= -1) and np.all(actions[:, 1:] >= 0) and np.all(actions <= 1)
    with pytest.raises(AssertionError, match="expected observations of shape"):
        controller.predict(np.zeros(10))


def test_save_load(tmp_path):
    controller = LinearController.from_params(np.arange(867, dtype=np.float64) / 867)
    controller.save(tmp_path / "controller.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["controller.npz"]  # no temporary or ".npz.npz" left
    np.testing.assert_array_equal(LinearController.load(tmp_path / "controller.npz").params, controller.params)
    with pytest.raises(UserError, match="no such file"):
        LinearController.load(tmp_path / "missing.npz")
    (tmp_path / "bad.npz").write_text("not numpy")
    with pytest.raises(UserError, match="not a controller file"):
        LinearController.load(tmp_path / "bad.npz")


def test_sb3_evaluate_policy_works_on_controller(wm_path):
    env = DummyVecEnv([lambda: Monitor(WorldModelObsWrapper(make_raw_env(max_episode_steps=20), wm_path))])
    controller = LinearController.from_params(np.random.default_rng(0).normal(0, 0.1, 867))
    env.seed(5)
    mean, _ = evaluate_policy(controller, env, n_eval_episodes=1)
    # SB3's evaluation of the controller is the episode this package plays on that seed
    alone = WorldModelObsWrapper(make_raw_env(max_episode_steps=20), wm_path)
    obs, _ = alone.reset(seed=5)
    total, done = 0.0, False
    while not done:
        obs, reward, terminated, truncated, _ = alone.step(controller.predict(obs)[0])
        total, done = total + float(reward), terminated or truncated
    alone.close()
    assert mean == pytest.approx(total, abs=1e-4) and mean != 0.0


def test_generation_seeds_are_deterministic_and_in_the_training_range():
    assert generation_seeds(3, 7, 4) == generation_seeds(3, 7, 4)
    assert generation_seeds(3, 7, 4) != generation_seeds(3, 8, 4)
    assert generation_seeds(3, 7, 4) != generation_seeds(4, 7, 4)
    assert all(TRAIN_SEED_BASE <= s < SEED_LIMIT for s in generation_seeds(0, 0, 100))


def _read_csv(path):
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def test_cmaes_parallel_run_equals_resumed_serial_run(wm_path, tmp_path):
    """An uninterrupted run in 2 worker processes == a run stopped after generation 1 and resumed, in-process."""
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    train_agent("cmaes", whole, wm_path, config=CMAES_TEST_CONFIG, generations=2, workers=2, progress_bar=False)
    train_agent("cmaes", resumed, wm_path, config=CMAES_TEST_CONFIG, generations=1, workers=0, progress_bar=False)
    assert len(_read_csv(resumed / "generations.csv")) == 1
    np.random.seed(12345)  # the ES must not depend on numpy's global generator
    train_agent("cmaes", resumed, wm_path, config=CMAES_TEST_CONFIG, generations=2, workers=0, progress_bar=False)

    keys = ("generation", "best", "mean", "worst", "sigma", "env_steps")
    rows_whole, rows_resumed = _read_csv(whole / "generations.csv"), _read_csv(resumed / "generations.csv")
    assert [[r[k] for k in keys] for r in rows_whole] == [[r[k] for k in keys] for r in rows_resumed]
    assert len(rows_whole) == 2 and float(rows_whole[0]["best"]) != float(rows_whole[0]["worst"])
    assert [r["env_steps"] for r in rows_whole] == ["200", "400"]  # the candidates' steps so far, selection apart
    assert _read_csv(whole / "selection.csv") == _read_csv(resumed / "selection.csv")
    for name in ("controller.npz", "best_model.npz", "best_candidate.npz"):
        np.testing.assert_array_equal(
            LinearController.load(whole / name).params, LinearController.load(resumed / name).params
        )

    info = json.loads((whole / "agent.json").read_text())
    assert info["algo"] == "cmaes" and info["obs"] == "world_model" and info["status"] == "done"
    assert info["world_model"]["sha256"] and info["controller"]["n_params"] == 867
    assert info["progress"]["generations"] == 2 and info["config"]["popsize"] == 4
    assert info["env_frames"] == 2 * 4 * 50 + 2 * 2 * 50  # candidates' and selection episodes' steps
    assert {"es_state.pkl", "tb", "agent.json"} <= {p.name for p in whole.iterdir()}

    # Rerunning a finished run is a no-op; the folder evaluates.
    train_agent("cmaes", whole, wm_path, config=CMAES_TEST_CONFIG, generations=2, workers=0, progress_bar=False)
    assert len(_read_csv(whole / "generations.csv")) == 2
    result = evaluate_agent(whole, episodes=2, workers=0, max_episode_steps=50)
    assert len(result.returns) == 2 and result.seeds == [1_000_000, 1_000_001]


def test_a_state_of_another_format_or_run_is_refused_and_left_alone(wm_path, tmp_path):
    out = tmp_path / "old"
    train_agent("cmaes", out, wm_path, config=CMAES_TEST_CONFIG, generations=1, workers=0, progress_bar=False)
    state_path = out / "es_state.pkl"
    state = pickle.loads(state_path.read_bytes())
    assert state.version == 2 and state.generation == 1 and state.settings["popsize"] == CMAES_TEST_CONFIG["popsize"]
    with pytest.raises(UserError, match=r"the run there has trials 1, not 2; rerun with the same trials"):
        train_agent("cmaes", out, wm_path, config={**CMAES_TEST_CONFIG, "trials": 2}, generations=2, workers=0)
    release_0_1 = {"version": 1, "es": state.es, "generation": 1}  # the dict release 0.1 wrote
    state_path.write_bytes(pickle.dumps(release_0_1))
    with pytest.raises(UserError, match=r"es_state.pkl': not of this sb3-worldmodel's state format 2; delete it"):
        train_agent("cmaes", out, wm_path, config=CMAES_TEST_CONFIG, generations=2, workers=0, progress_bar=False)
    assert pickle.loads(state_path.read_bytes()).keys() == release_0_1.keys()
    assert len(_read_csv(out / "generations.csv")) == 1


def test_a_run_killed_after_its_last_generation_is_marked_done_on_rerun(wm_path, tmp_path):
    """A kill between the last generation's saved state and the final agent.json leaves the folder as it was
    at the start ("running", no progress); the rerun has no generation left to play and marks it done."""
    config = {**CMAES_TEST_CONFIG, "popsize": 3, "eval_episodes": 1}
    run = tmp_path / "run"
    train_agent("cmaes", run, wm_path, config=config, generations=1, workers=0, progress_bar=False)
    finished = json.loads((run / "agent.json").read_text())
    killed = {**finished, "status": "running"}
    killed["progress"] = {"generations": 0, "best_score": None, "best_generation": None, "env_frames": 0}
    (run / "agent.json").write_text(json.dumps(killed))
    train_agent("cmaes", run, wm_path, config=config, generations=1, workers=0, progress_bar=False)
    again = json.loads((run / "agent.json").read_text())
    assert again["status"] == "done" and again["progress"] == finished["progress"]
    assert again["progress"]["generations"] == 1 and again["env_frames"] == finished["env_frames"] > 0


def test_cmaes_refuses_to_resume_with_other_settings(wm_path, tmp_path):
    config = {**CMAES_TEST_CONFIG, "popsize": 3, "eval_episodes": 1}
    train_agent("cmaes", tmp_path / "run", wm_path, config=config, generations=1, workers=0, progress_bar=False)
    with pytest.raises(UserError, match="popsize 3, not 4; rerun with the same popsize"):
        train_agent(
            "cmaes", tmp_path / "run", wm_path, config=config, generations=2, popsize=4, workers=0, progress_bar=False
        )
    with pytest.raises(UserError, match="batch_episodes 8, not 2; rerun with the same batch_episodes"):
        train_agent(
            "cmaes",
            tmp_path / "run",
            wm_path,
            config=config,
            generations=2,
            batch_episodes=2,
            workers=0,
            progress_bar=False,
        )
    with pytest.raises(UserError, match="holds a cmaes agent on world_model, not ppo"):
        train_agent("ppo", tmp_path / "run", wm_path, config={"vec_env": "dummy"}, progress_bar=False)


def test_cmaes_refuses_two_candidates_which_pycma_cannot_run(wm_path, tmp_path):
    with pytest.raises(UserError, match="cmaes needs popsize >= 3"):
        train_agent("cmaes", tmp_path / "run", wm_path, config=CMAES_TEST_CONFIG, popsize=2, progress_bar=False)


def test_cmaes_needs_a_world_model(tmp_path):
    with pytest.raises(UserError, match=r"^pixels: cmaes \(CMA-ES\) trains on world-model observations \[z, h\] only$"):
        train_agent("cmaes", tmp_path / "run", pixels=True)


def test_cli_train(wm_path, tmp_path, capsys):
    config = tmp_path / "cmaes.yaml"
    config.write_text("algo: cmaes\npopsize: 3\nsigma0: 1.0\neval_episodes: 1\n")
    out = tmp_path / "agent"
    argv = ["train", "cmaes", "--wm", wm_path, "--out", str(out), "--config", str(config), "--generations", "1"]
    cli.main([*argv, "--workers", "0", "--max-steps", "20", "--seed", "3", "--no-progress"])
    assert f"sb3-wm evaluate {out}" in capsys.readouterr().out
    info = json.loads((out / "agent.json").read_text())
    assert info["seed"] == 3 and info["config"]["popsize"] == 3 and info["config"]["max_episode_steps"] == 20
    assert info["config"]["generations"] == 1 and info["status"] == "done"


def test_controller_files_keep_their_squashing(tmp_path):
    params = np.random.default_rng(2).normal(size=867)
    for squash in ("clip_brake", "affine"):
        LinearController.from_params(params, squash=squash).save(tmp_path / f"{squash}.npz")
        assert LinearController.load(tmp_path / f"{squash}.npz").squash == squash
    weight, bias = LinearController.from_params(params).weight, LinearController.from_params(params).bias
    with open(tmp_path / "unsquashed.npz", "wb") as file:  # a file without its squashing is not a controller file
        np.savez(file, weight=weight, bias=bias)
    with pytest.raises(UserError, match=r"controller '.*unsquashed.npz': not a controller file \('squash is not"):
        LinearController.load(tmp_path / "unsquashed.npz")


def test_no_progress_patience_cuts_training_episodes_only(wm_path, tmp_path):
    from sb3_worldmodel.agents.episodes import AgentSpec, EpisodeRunner

    still = np.zeros(LinearController.n_params(288, 3))  # W = 0, b = 0: no gas, the car stands
    for patience, length in ((None, 50), (5, 6)):
        spec = AgentSpec(world_model=wm_path, max_episode_steps=50, no_progress_patience=patience)
        with EpisodeRunner(spec) as runner:
            assert runner.run([0], params=[still])[1][0, 0] == length  # the start tile pays, then 5 steps

    out = tmp_path / "cut"
    config = {**CMAES_TEST_CONFIG, "sigma0": 0.01, "generations": 2, "eval_episodes": 1, "no_progress_patience": 5}
    train_agent("cmaes", out, wm_path, config=config, workers=0, progress_bar=False)
    frames = json.loads((out / "agent.json").read_text())["env_frames"]
    selection = 2 * 50  # two checks of one full 50-step episode each
    assert selection + 2 * 4 <= frames < selection + 2 * 4 * 50  # 2 generations x 4 candidates, cut short
    with pytest.raises(UserError, match="no_progress_patience"):
        train_agent("cmaes", out, wm_path, config={**config, "no_progress_patience": 9}, workers=0, progress_bar=False)
    charged = {**config, "skipped_tile_penalty": 5.0}
    with pytest.raises(UserError, match="skipped_tile_penalty"):  # another training shaping: another run
        train_agent("cmaes", out, wm_path, config=charged, workers=0, progress_bar=False)
    for batch in (1, 4):
        spec = AgentSpec(world_model=wm_path, skipped_tile_penalty=5.0, batch_episodes=batch)
        _, env = spec.build()
        make_env = env._make_env if batch > 1 else lambda env=env: env.env
        assert type(make_env()).__name__ == "SkippedTilePenalty"


def test_cmaes_tiles_is_cmaes_tuned_with_the_skipped_tile_charge():
    import dataclasses

    from sb3_worldmodel.agents import load_config

    tuned, tiles = load_config("cmaes", "ablations/cmaes_tuned"), load_config("cmaes", "ablations/cmaes_tiles")
    assert tuned.skipped_tile_penalty == 0.0 and tiles.skipped_tile_penalty == 30.0
    assert dataclasses.replace(tiles, skipped_tile_penalty=0.0) == tuned


def test_cmaes_best_is_cmaes_tiles_with_pycmas_default_population():
    import dataclasses

    import cma

    from sb3_worldmodel.agents import load_config
    from sb3_worldmodel.agents.controller import LinearController

    tiles, pop24 = load_config("cmaes", "ablations/cmaes_tiles"), load_config("cmaes", "cmaes_best")
    pycma_default = cma.CMAEvolutionStrategy(np.zeros(LinearController.n_params()), 0.1, {"verbose": -9}).popsize
    assert pop24.popsize == pycma_default == 24
    assert dataclasses.replace(pop24, popsize=tiles.popsize) == tiles
