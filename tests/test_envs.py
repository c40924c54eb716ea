"""FastCarRacing: bit-identical frames vs stock CarRacing-v3, registration, the version guard and the factory."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.box2d.car_racing import PLAYFIELD, CarRacing

from sb3_worldmodel.envs import (
    DEFAULT_ENV_ID,
    FAST_ENV_ID,
    FAST_ENV_ID_QUALIFIED,
    STOCK_ENV_ID,
    FastCarRacing,
    car_racing_source_hash,
    fast_env_supported,
    make_car_racing,
    resolve_env_id,
)
from sb3_worldmodel.envs import car_racing as envs


def _rollout(env_id: str, seed: int, steps: int, policy: str = "random", render: bool = False, **kwargs):
    """Observations (reset one first), (reward, terminated, truncated, lap_finished) per step, render() frames."""
    env = gym.make(env_id, **kwargs)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    observations, transitions, frames = [obs], [], []
    for i in range(steps):
        if policy == "random":
            action = env.action_space.sample()
        else:  # full throttle with a slow weave: leaves the track and drives far across the grass
            action = np.array([0.4 * np.sin(i / 30.0), 1.0, 0.0], dtype=np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        transitions.append((reward, terminated, truncated, info.get("lap_finished")))
        if render and i % 20 == 0:
            frames.append(env.render())
        if terminated or truncated:
            break
    env.close()
    return observations, transitions, frames


def _assert_same_rollouts(seed: int, steps: int, policy: str = "random", render: bool = False, **kwargs) -> list:
    stock_obs, stock_tr, stock_frames = _rollout(STOCK_ENV_ID, seed, steps, policy, render, **kwargs)
    fast_obs, fast_tr, fast_frames = _rollout(FAST_ENV_ID, seed, steps, policy, render, **kwargs)
    assert len(stock_obs) == len(fast_obs)
    for t, (a, b) in enumerate(zip(stock_obs, fast_obs, strict=True)):
        assert a.dtype == b.dtype == np.uint8 and a.shape == b.shape == (96, 96, 3)
        assert np.array_equal(a, b), f"observation {t} differs (seed {seed})"
    assert stock_tr == fast_tr  # rewards, terminated, truncated, lap_finished, exactly
    assert len(stock_frames) == len(fast_frames)
    for t, (a, b) in enumerate(zip(stock_frames, fast_frames, strict=True)):
        assert np.array_equal(a, b), f"render() frame {t} differs (seed {seed})"
    return stock_tr


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pixel_identity_random_actions(seed):
    assert len(_assert_same_rollouts(seed, 300)) == 300


def test_envs_of_one_thread_share_render_surfaces_without_mixing_frames():
    """Interleaved fast envs (one canvas for the thread) give each its own rollout's frames, and the stock ones."""
    alone = [_rollout(STOCK_ENV_ID, seed, 60, policy="weave")[0] for seed in (4, 5)]
    envs = [gym.make(FAST_ENV_ID) for _ in alone]
    together = [[env.reset(seed=seed)[0]] for env, seed in zip(envs, (4, 5), strict=True)]
    for i in range(60):
        for env, frames in zip(envs, together, strict=True):
            frames.append(env.step(np.array([0.4 * np.sin(i / 30.0), 1.0, 0.0], dtype=np.float32))[0])
    for env in envs:
        env.close()
    assert envs[0].unwrapped._surfaces()[0] is envs[1].unwrapped._surfaces()[0]
    for ours, stock in zip(together, alone, strict=True):
        assert len(ours) == len(stock) and all(np.array_equal(a, b) for a, b in zip(ours, stock, strict=True))


def test_pixel_identity_full_episode():
    # Full throttle: runs off the track and over the grass until the TimeLimit (or until it leaves the playfield).
    transitions = _assert_same_rollouts(3, 1000, policy="throttle")
    _, terminated, truncated, _ = transitions[-1]
    assert terminated or truncated


def test_pixel_identity_variants():
    _assert_same_rollouts(4, 120, domain_randomize=True)
    _assert_same_rollouts(5, 120, continuous=False)
    _assert_same_rollouts(6, 120, render=True, render_mode="rgb_array")  # particles, 600x400 frames
    _assert_same_rollouts(7, 60, render=True, render_mode="state_pixels")


def test_pixel_identity_leaving_playfield():
    """Start next to the playfield's edge and steer out of it: the -100 termination and the edge frames match."""

    def rollout(env_id: str):
        env = gym.make(env_id)
        env.reset(seed=9)
        car = env.unwrapped.car
        hull_x, hull_y = car.hull.position
        for body in [car.hull, *car.wheels]:
            x, y = body.position
            body.position = (x - hull_x + PLAYFIELD - 4.0, y - hull_y)
        observations, transitions = [], []
        for _ in range(200):
            obs, reward, terminated, truncated, info = env.step(np.array([1.0, 1.0, 0.0], dtype=np.float32))
            observations.append(obs)
            transitions.append((reward, terminated, truncated, info.get("lap_finished")))
            if terminated or truncated:
                break
        env.close()
        return observations, transitions

    stock_obs, stock_tr = rollout(STOCK_ENV_ID)
    fast_obs, fast_tr = rollout(FAST_ENV_ID)
    assert stock_tr == fast_tr and stock_tr[-1] == (-100, True, False, False)
    assert all(np.array_equal(a, b) for a, b in zip(stock_obs, fast_obs, strict=True))


def test_pixel_identity_arbitrary_states():
    """Render the same state both ways, incl. the playfield edge, the zoom-in, right angles and HUD values."""
    env = FastCarRacing()
    env.reset(seed=11)
    rng = np.random.default_rng(0)
    for k in range(150):
        if k % 3:
            along = rng.uniform(-PLAYFIELD - 30, PLAYFIELD + 30)
            off = PLAYFIELD + rng.uniform(-60, 15)
            x, y = [(off, along), (-off, along), (along, off), (along, -off)][k % 4]
        else:
            x, y = rng.uniform(-PLAYFIELD, PLAYFIELD, 2)
        env.car.hull.position = (float(x), float(y))
        env.car.hull.angle = float(rng.uniform(-10, 10) if k % 2 else rng.integers(-4, 5) * np.pi / 2)
        env.t = float(rng.uniform(0, 1.2) if k % 5 == 0 else 5.0)
        env.reward = float(rng.uniform(-200, 1000))
        stock = CarRacing._render(env, "state_pixels")
        fast = env._render("state_pixels")
        assert np.array_equal(stock, fast), f"state {k} differs"
    env.close()


def test_registration():
    env = gym.make(FAST_ENV_ID)
    assert isinstance(env.unwrapped, FastCarRacing)
    assert env.spec is not None and env.spec.max_episode_steps == gym.spec(STOCK_ENV_ID).max_episode_steps == 1000
    assert env.observation_space == gym.make(STOCK_ENV_ID).observation_space
    env.close()
    env = gym.make(FAST_ENV_ID_QUALIFIED, continuous=False)
    assert isinstance(env.unwrapped, FastCarRacing) and env.action_space == gym.spaces.Discrete(5)
    env.close()
    assert DEFAULT_ENV_ID == FAST_ENV_ID


def test_make_vec_env_with_string_id():
    from stable_baselines3.common.env_util import make_vec_env

    vec_env = make_vec_env(FAST_ENV_ID, n_envs=2, seed=0)
    obs = vec_env.reset()
    assert obs.shape == (2, 96, 96, 3)
    obs, rewards, dones, _ = vec_env.step(np.zeros((2, 3), dtype=np.float32))
    assert obs.shape == (2, 96, 96, 3) and rewards.shape == (2,)
    vec_env.close()


def test_subproc_vec_env_with_qualified_id():
    # Fresh worker processes have not imported sb3_worldmodel.envs; the "module:id" form imports it for them.
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    vec_env = make_vec_env(FAST_ENV_ID_QUALIFIED, n_envs=1, seed=0, vec_env_cls=SubprocVecEnv)
    assert vec_env.reset().shape == (1, 96, 96, 3)
    assert vec_env.get_attr("spec")[0].id == FAST_ENV_ID
    vec_env.close()


def test_factory_and_resolution():
    assert fast_env_supported(), (
        f"installed gymnasium {gym.__version__}'s CarRacing hash {car_racing_source_hash()} is not the verified one"
    )
    assert resolve_env_id(True) == FAST_ENV_ID
    assert resolve_env_id(False) == STOCK_ENV_ID
    env = make_car_racing(fast=True, render_mode="rgb_array")
    assert isinstance(env.unwrapped, FastCarRacing) and env.render_mode == "rgb_array"
    env.close()
    env = make_car_racing(fast=False, domain_randomize=True)
    assert type(env.unwrapped) is CarRacing and env.unwrapped.domain_randomize
    env.close()


def test_verified_range_contains_installed_gymnasium():
    packaging_version = pytest.importorskip("packaging.version")
    specifiers = pytest.importorskip("packaging.specifiers")
    assert packaging_version.Version(gym.__version__) in specifiers.SpecifierSet(envs.VERIFIED_GYMNASIUM)


def test_fallback_on_source_mismatch(monkeypatch):
    assert not fast_env_supported(source_hash="0" * 64)
    assert not fast_env_supported(expected="0" * 64)
    monkeypatch.setattr(envs, "_warned", set())
    with pytest.warns(RuntimeWarning, match=rf"gymnasium {gym.__version__}.*stock CarRacing-v3"):
        assert resolve_env_id(True, source_hash="0" * 64) == STOCK_ENV_ID

    # make_car_racing falls back to stock CarRacing-v3 when the verified hash does not match, warning once.
    monkeypatch.setattr(envs, "_warned", set())
    monkeypatch.setattr(envs, "CAR_RACING_SOURCE_SHA256", "0" * 64)
    with pytest.warns(RuntimeWarning, match=rf"gymnasium {gym.__version__}"):
        env = make_car_racing(fast=True)
    assert env.spec is not None and env.spec.id == STOCK_ENV_ID and type(env.unwrapped) is CarRacing
    env.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_car_racing(fast=True).close()  # no second warning

    # The fast id itself still works then, rendering with the stock code.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fast = gym.make(FAST_ENV_ID)
    assert not fast.unwrapped._fast_render
    stock = gym.make(STOCK_ENV_ID)
    for env in (fast, stock):
        env.reset(seed=0)
    action = np.array([0.1, 0.5, 0.0], dtype=np.float32)
    for _ in range(5):
        assert np.array_equal(fast.step(action)[0], stock.step(action)[0])
    fast.close()
    stock.close()
