"""WorldModelObsWrapper on the real CarRacing-v3, under Gymnasium's and SB3's checkers and SB3 PPO."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_worldmodel import UserError, VecWorldModel, WorldModel, WorldModelObsWrapper


def make_wrapped(wm, max_episode_steps: int | None = None) -> WorldModelObsWrapper:
    return WorldModelObsWrapper(gym.make("CarRacing-v3", max_episode_steps=max_episode_steps), wm)


def test_observation_space_and_reset(wm_path):
    env = make_wrapped(wm_path)
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (288,), np.float32)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (288,) and obs.dtype == np.float32
    assert np.all(obs[32:] == 0.0), "h must be zero after reset"
    assert np.any(obs[:32] != 0.0)
    env.step(np.array([0.0, 1.0, 0.0], dtype=np.float32))
    obs, _ = env.reset(seed=0)
    assert np.all(obs[32:] == 0.0)


def test_hidden_state_advances_and_depends_on_action(wm_path):
    model = WorldModel.load(wm_path)
    left, right = make_wrapped(model), make_wrapped(model)
    left.reset(seed=0)
    right.reset(seed=0)
    obs_left, *_ = left.step(np.array([-1.0, 0.0, 0.0], dtype=np.float32))
    obs_right, *_ = right.step(np.array([1.0, 0.0, 0.0], dtype=np.float32))
    assert np.any(obs_left[32:] != 0.0), "h must advance on step"
    assert not np.allclose(obs_left[32:], obs_right[32:]), "h must depend on the action"
    h1 = left.hidden.copy()
    obs_left, *_ = left.step(np.array([-1.0, 0.0, 0.0], dtype=np.float32))
    assert not np.allclose(h1, obs_left[32:])


def test_step_follows_the_data_flow(wm_path):
    model = WorldModel.load(wm_path)
    env, raw = make_wrapped(model), gym.make("CarRacing-v3")
    obs, _ = env.reset(seed=4)
    frame, _ = raw.reset(seed=4)
    action = np.array([0.3, 0.5, 0.0], dtype=np.float32)
    z = model.encode(frame[None])
    state = model.step(z, action, model.initial_state(1))
    frame, *_ = raw.step(action)
    obs, *_ = env.step(action)
    np.testing.assert_array_equal(obs, np.concatenate([model.encode(frame[None])[0], state[0][0]]))


def test_passes_gymnasium_and_sb3_checkers(wm_path):
    gym_check_env(make_wrapped(wm_path), skip_render_check=True)
    sb3_check_env(make_wrapped(wm_path), warn=True)


def test_rejects_envs_without_carracing_frames(wm_path):
    with pytest.raises(UserError, match="96x96x3 uint8 frames"):
        WorldModelObsWrapper(gym.make("Pendulum-v1"), wm_path)
    with pytest.raises(UserError, match="3-d Box actions"):
        WorldModelObsWrapper(gym.make("CarRacing-v3", continuous=False), wm_path)


def test_subproc_vec_env_runs(wm_path):
    venv = make_vec_env(
        "CarRacing-v3",
        n_envs=2,
        wrapper_class=WorldModelObsWrapper,
        wrapper_kwargs=dict(ckpt=wm_path),
        vec_env_cls=SubprocVecEnv,
        seed=0,
    )
    try:
        obs = venv.reset()
        assert obs.shape == (2, 288)
        for _ in range(50):
            obs, rewards, dones, infos = venv.step(np.tile([0.0, 0.5, 0.0], (2, 1)).astype(np.float32))
        assert obs.shape == (2, 288) and np.any(obs[:, 32:] != 0.0)
    finally:
        venv.close()
    # each subprocess env gives what the same wrapper gives in this process on its seed (0 + index)
    for index in range(2):
        env = WorldModelObsWrapper(gym.make("CarRacing-v3"), wm_path)
        env.reset(seed=index)
        for _ in range(50):
            alone, *_ = env.step(np.array([0.0, 0.5, 0.0], np.float32))
        env.close()
        np.testing.assert_allclose(obs[index], alone, atol=1e-5)


def test_sb3_ppo_learns_on_the_wrapped_env(wm_path):
    env = make_wrapped(wm_path, max_episode_steps=100)
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=2, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(256)
    assert model.num_timesteps >= 256
    assert any(not np.allclose(b, a.detach()) for b, a in zip(before, model.policy.parameters(), strict=True))


def test_vec_world_model_equals_per_env_wrapper_across_episode_boundaries(wm_path):
    model = WorldModel.load(wm_path)
    lengths = [7, 11, 9]  # envs finish at different steps
    raw = DummyVecEnv([lambda n=n: gym.make("CarRacing-v3", max_episode_steps=n) for n in lengths])
    per_env = DummyVecEnv(
        [lambda n=n: WorldModelObsWrapper(gym.make("CarRacing-v3", max_episode_steps=n), model) for n in lengths]
    )
    batched = VecWorldModel(raw, model)
    assert batched.observation_space == per_env.observation_space
    for venv in (batched, per_env):
        venv.seed(3)
    np.testing.assert_allclose(batched.reset(), per_env.reset(), atol=1e-5)
    rng = np.random.default_rng(0)
    boundaries = 0
    for _ in range(25):
        actions = rng.uniform([-1, 0, 0], [1, 1, 1], size=(3, 3)).astype(np.float32)
        obs_b, rew_b, done_b, info_b = batched.step(actions)
        obs_p, rew_p, done_p, info_p = per_env.step(actions)
        np.testing.assert_allclose(obs_b, obs_p, atol=1e-5)
        np.testing.assert_array_equal(rew_b, rew_p)
        np.testing.assert_array_equal(done_b, done_p)
        for i in np.flatnonzero(done_b):
            boundaries += 1
            np.testing.assert_allclose(info_b[i]["terminal_observation"], info_p[i]["terminal_observation"], atol=1e-5)
            assert np.all(obs_b[i, 32:] == 0.0)
    assert boundaries >= 5
    batched.close()
    per_env.close()


def test_vec_world_model_rejects_pixel_less_envs(wm_path):
    with pytest.raises(UserError, match="VecWorldModel"):
        VecWorldModel(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), wm_path)
