"""Linear controllers played in lock-step through one batched world model: the same episodes, grouped by task."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from sb3_worldmodel.agents.controller import LinearController
from sb3_worldmodel.agents.episodes import AgentSpec, EpisodeRunner, run_episode
from sb3_worldmodel.agents.lockstep import LockstepEpisodes, batch_slices
from sb3_worldmodel.envs.factory import make_raw_env
from sb3_worldmodel.wrappers import WorldModelObsWrapper, load_world_model

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SEEDS = [2_000_003, 2_000_004]


def _candidates(count: int) -> list[np.ndarray]:
    """Controllers that steer on h, with gas on and brake off, so that a wrong h changes the return."""
    rng = np.random.default_rng(7)
    params = []
    for _ in range(count):
        controller = LinearController.from_params(np.zeros(LinearController.n_params()))
        controller.weight[0, 32:] = rng.normal(0, 2.0, 256)  # steering from h
        controller.bias[:] = [0.0, 1.0, -1.0]
        params.append(controller.params)
    params[-1] = np.zeros(LinearController.n_params())  # W = 0: half gas, straight on, the longest episode
    return params


@pytest.mark.parametrize("count, batch", [(16, 8), (10, 8), (7, 3), (1, 8), (5, 1)])
def test_batches_cover_the_tasks_in_order_in_near_equal_groups(count, batch):
    parts = batch_slices(count, batch)
    assert [i for part in parts for i in range(count)[part]] == list(range(count))
    sizes = [part.stop - part.start for part in parts]
    assert max(sizes) <= batch and max(sizes) - min(sizes) <= 1 and len(parts) == -(-count // batch)


class Recording(LinearController):
    """A linear controller that keeps every observation it acts on."""

    def __init__(self, params: np.ndarray) -> None:
        base = LinearController.from_params(params)
        super().__init__(base.weight, base.bias, base.squash)
        self.seen: list[np.ndarray] = []

    def act(self, observation: np.ndarray) -> np.ndarray:
        self.seen.append(np.array(observation))
        return super().act(observation)


def test_lockstep_episodes_are_the_wrapped_env_episodes(wm_path):
    """Every observation, return and length equals the wrapper's, while episodes of different lengths leave."""
    make_env = functools.partial(make_raw_env, True, None, 150, 40)
    params = _candidates(5)
    alone = [Recording(p) for p in params]
    env = WorldModelObsWrapper(make_env(), wm_path)
    wrapped = [run_episode(controller, env, SEEDS[0]) for controller in alone]
    together = [Recording(p) for p in params]
    player = LockstepEpisodes(load_world_model(wm_path), make_env)
    np.testing.assert_allclose(player.play(together, [SEEDS[0]] * len(params)), wrapped, atol=1e-6)
    lengths = [length for _, length in wrapped]
    assert lengths[0] < lengths[-1] and len(set(lengths)) > 2  # the batch shrank, and not only from its end
    for one, other in zip(alone, together, strict=True):
        np.testing.assert_allclose(np.stack(other.seen), np.stack(one.seen), atol=1e-4)  # batched float rounding
    fewer = [Recording(p) for p in params[:2]]  # a smaller batch on the same player reuses its first envs
    np.testing.assert_allclose(player.play(fewer, [SEEDS[0]] * 2), wrapped[:2], atol=1e-6)
    player.close()
    env.close()


def test_lockstep_results_depend_on_the_batches_not_on_the_workers(wm_path):
    spec = AgentSpec(world_model=wm_path, max_episode_steps=30, batch_episodes=2)
    params = _candidates(3)
    with EpisodeRunner(spec, workers=0) as runner:
        in_process = runner.run(SEEDS, params=params)
    with EpisodeRunner(spec, workers=2) as runner:
        pooled = runner.run(SEEDS, params=params)
    for ours, theirs in zip(in_process, pooled, strict=True):
        np.testing.assert_array_equal(ours, theirs)
    assert in_process[0].shape == (3, 2)
