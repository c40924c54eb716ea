"""The dream envs: Gymnasium's and SB3's checkers, the batched VecEnv against the single env, the MDN's heads."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.vec_env import VecCheckNan

from sb3_worldmodel import cli
from sb3_worldmodel.agents.controller import LinearController
from sb3_worldmodel.agents.dream import DreamRunner
from sb3_worldmodel.agents.episodes import run_episode
from sb3_worldmodel.agents.train import train_agent
from sb3_worldmodel.data.collect import CollectConfig, collect_rollouts
from sb3_worldmodel.data.rollouts import Rollout
from sb3_worldmodel.dream import (
    DreamConfig,
    WorldModelDreamEnv,
    WorldModelDreamVecEnv,
    head_metrics,
    sample_mixture,
    write_dream_video,
)
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.models.mdrnn import MDRNNOutput
from sb3_worldmodel.models.world_model import init_world_model
from sb3_worldmodel.wrappers import WorldModelObsWrapper

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def starts(tmp_path_factory) -> str:
    """A rollout folder of 3 short real rollouts: the dreams' first frames."""
    out = tmp_path_factory.mktemp("starts")
    collect_rollouts(CollectConfig(str(out), rollouts=3, workers=1, max_steps=3, progress=False))
    return str(out)


def never_done(seed: int = 0, reward: float | None = None, done_bias: float = -20.0):
    """An untrained world model whose done head never fires (and, with ``reward``, a constant reward head)."""
    model = init_world_model(seed)
    with torch.no_grad():
        model.mdrnn.head.bias[-1] = done_bias
        model.mdrnn.head.weight[-1] = 0.0
        if reward is not None:
            model.mdrnn.head.bias[-2] = reward
            model.mdrnn.head.weight[-2] = 0.0
    return model


def test_single_dream_passes_gymnasium_and_sb3_checkers(starts):
    env = WorldModelDreamEnv(never_done(), starts=[starts], max_episode_steps=50, render_mode="rgb_array")
    gym_check_env(env)
    sb3_check_env(env)
    assert env.render().shape == (64, 64, 3)


def test_single_dream_from_fresh_real_resets_counts_real_frames(wm_path):
    env = WorldModelDreamEnv(wm_path, max_episode_steps=5)
    sb3_check_env(env)
    assert env.real_frames > 0
    before = env.real_frames
    first, _ = env.reset(seed=3)
    assert env.real_frames == before + 1
    real = WorldModelObsWrapper(gym.make("CarRacing-v3"), wm_path)
    # the first observation is a real first frame's latent with h = 0, as the wrapper gives on a reset
    assert np.all(first[32:] == 0.0) and first.shape == real.observation_space.shape


def test_batched_dream_equals_single_dream_and_restarts_done_dreams(starts):
    model = never_done()
    single = WorldModelDreamEnv(model, 1.3, [starts], max_episode_steps=7)
    batched = WorldModelDreamVecEnv(model, 1, 1.3, [starts], max_episode_steps=7)
    batched.seed(11)
    observations = batched.reset()
    obs, _ = single.reset(seed=11)
    np.testing.assert_array_equal(observations[0], obs)
    rng = np.random.default_rng(0)
    for _ in range(7):
        action = rng.uniform(single.action_space.low, single.action_space.high).astype(np.float32)
        obs, reward, terminated, truncated, _ = single.step(action)
        observations, rewards, dones, infos = batched.step(action[None])
        assert rewards[0] == pytest.approx(reward)
    assert truncated and not terminated and dones[0] and infos[0]["TimeLimit.truncated"]
    np.testing.assert_array_equal(infos[0]["terminal_observation"], obs)
    assert np.all(observations[0, 32:] == 0.0), "a restarted dream has h = 0"


def test_batched_dream_under_vec_check_nan_and_ppo(starts):
    venv = VecCheckNan(WorldModelDreamVecEnv(never_done(done_bias=0.0), 4, starts=[starts], max_episode_steps=6))
    venv.seed(0)
    obs = venv.reset()
    assert obs.shape == (4, 288) and obs.dtype == np.float32
    assert (
        venv.observation_space.contains(obs[0])
        and venv.action_space == WorldModelDreamEnv(never_done(), starts=[starts]).action_space
    )
    ended = 0
    for _ in range(12):
        obs, rewards, dones, infos = venv.step(np.stack([venv.action_space.sample() for _ in range(4)]))
        assert rewards.shape == dones.shape == (4,) and rewards.dtype == np.float32
        for i in np.flatnonzero(dones):
            ended += 1
            assert infos[i]["terminal_observation"].shape == (288,)
            assert np.all(obs[i, 32:] == 0.0)
    assert ended > 0
    PPO("MlpPolicy", venv, n_steps=8, batch_size=16, n_epochs=1, seed=0, device="cpu").learn(16)


def test_reward_and_done_heads_drive_the_dream(starts):
    env = WorldModelDreamEnv(never_done(reward=2.5), starts=[starts], max_episode_steps=4)
    env.reset(seed=0)
    _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
    assert reward == pytest.approx(2.5) and not terminated and not truncated
    ending = WorldModelDreamEnv(never_done(done_bias=20.0), starts=[starts])
    ending.reset(seed=0)
    assert ending.step(ending.action_space.sample())[2] is True


def test_temperature_scales_weights_and_sigmas():
    # two components: weights (0.8, 0.2), sigmas (1, 3), means (0, 100)
    b, z = 200_000, 1
    mus = torch.tensor([[[0.0], [100.0]]]).expand(b, 2, z)
    sigmas = torch.tensor([[[1.0], [3.0]]]).expand(b, 2, z)
    log_pi = torch.log(torch.tensor([[0.8, 0.2]])).expand(b, 2)
    output = MDRNNOutput(mus, sigmas, log_pi, torch.zeros(b), torch.zeros(b))
    generator = torch.Generator().manual_seed(0)
    for temperature in (0.5, 1.0, 2.0):
        samples = sample_mixture(
            output, temperature, torch.rand(b, generator=generator), torch.randn(b, z, generator=generator)
        )[:, 0]
        weights = torch.softmax(torch.log(torch.tensor([0.8, 0.2])) / temperature, 0)
        second = samples > 50
        assert second.float().mean().item() == pytest.approx(weights[1].item(), abs=0.005)
        assert samples[~second].std().item() == pytest.approx(math.sqrt(temperature), rel=0.02)
        assert samples[second].std().item() == pytest.approx(3 * math.sqrt(temperature), rel=0.03)
    with pytest.raises(UserError, match="temperature"):
        DreamConfig(temperature=0.0)


def test_dream_video_is_an_mp4_of_decoded_frames(starts, tmp_path):
    path = tmp_path / "dream.mp4"
    summary = write_dream_video(never_done(), path, steps=9, starts=[starts], scale=2)
    assert summary["steps"] == 9 and summary["real_frames"] == 0
    capture = cv2.VideoCapture(str(path))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 10 and int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)) == 128
    capture.release()
    with pytest.raises(UserError, match=r"^video '.*dream\.avi': give an \.mp4 file$"):
        write_dream_video(never_done(), tmp_path / "dream.avi", steps=2, starts=[starts])


def test_dream_runner_scores_a_controller_as_the_single_dream_env_does(starts):
    model = never_done(done_bias=-1.0)  # the done head fires now and then: episodes of different lengths
    config = DreamConfig(temperature=0.7, starts=[starts], max_episode_steps=40)
    params = np.random.default_rng(0).normal(0, 0.3, size=(3, 867))
    with DreamRunner(model, config) as runner:
        returns, lengths = runner.run([5, 6], params=params)
    assert returns.shape == lengths.shape == (3, 2) and runner.dream_steps == lengths.sum()
    env = WorldModelDreamEnv(model, 0.7, [starts], max_episode_steps=40)
    for p in (0, 2):
        for s, seed in enumerate((5, 6)):
            total, length = run_episode(LinearController.from_params(params[p]), env, seed)
            assert (length, total) == (lengths[p, s], pytest.approx(returns[p, s], rel=1e-5, abs=1e-5))


def test_train_cmaes_in_the_dream_selects_in_the_real_env(wm_path, starts, tmp_path):
    out = tmp_path / "dreamt"
    argv = ["train", "cmaes", "--wm", wm_path, "--out", str(out), "--dream", "--temperature", "1.5"]
    argv += ["--generations", "2", "--popsize", "4", "--eval-every", "1", "--eval-episodes", "1", "--max-steps", "20"]
    cli.main([*argv, "--workers", "0", "--no-progress"])
    info = json.loads((out / "agent.json").read_text())
    assert info["dream"] == {"temperature": 1.5, "starts": None, "done_threshold": 0.5, "max_episode_steps": 20}
    selection = np.loadtxt(out / "selection.csv", delimiter=",", skiprows=1, ndmin=2)
    assert len(selection) == 2
    # real frames: 2 selection episodes of at most 20 steps, plus one fresh real first frame per dream (2 x 1)
    assert 2 < info["env_frames"] <= 2 * 20 + 2 and info["progress"]["env_frames"] == info["env_frames"]
    assert 2 * 4 <= info["dream_steps"] <= 2 * 4 * 20
    with pytest.raises(SystemExit):  # another temperature is another run
        cli.main([*argv[:-1], "1.0", "--workers", "0", "--no-progress", "--generations", "3"])


def test_train_ppo_in_the_dream(starts, tmp_path):
    wm = tmp_path / "wm.pt"
    never_done(done_bias=-2.0).save(wm)
    config = {"max_episode_steps": 30, "eval_episodes": 1, "eval_every": 80, "vec_env": "dummy", "n_envs": 2}
    dream = DreamConfig(temperature=0.5, starts=[starts], max_episode_steps=30)
    out = train_agent(
        "ppo", tmp_path / "ppo", wm, config=config, timesteps=80, device="cpu", progress_bar=False, dream=dream
    )
    info = json.loads((out / "agent.json").read_text())
    assert info["dream"]["temperature"] == 0.5 and info["dream_steps"] == 80
    assert info["env_frames"] == info["progress"]["eval_frames"] > 0  # only the real selection episodes
    assert (out / "best_model.zip").is_file()


def test_head_metrics_on_recorded_rollouts(starts):
    # a constant reward head: its error is the real rewards' distance from that constant
    metrics = head_metrics(never_done(reward=-0.1), [starts])
    assert metrics["steps"] == 3 * 3 and metrics["done_predicted"] == 0 and metrics["done_precision"] is None
    assert metrics["predicted_reward_mean"] == pytest.approx(-0.1)
    real = np.concatenate([Rollout.load(path).rewards for path in sorted(Path(starts).glob("rollout_*.npz"))])
    assert metrics["reward_mae"] == pytest.approx(np.abs(real + 0.1).mean(), abs=1e-5)
    always = head_metrics(never_done(done_bias=20.0), [starts])
    assert always["done_predicted"] == 9 and always["done_precision"] == (0.0 if always["done_positives"] == 0 else 1)
