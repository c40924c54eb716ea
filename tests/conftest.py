"""Shared fixtures: an untrained world model on disk, and a few real CarRacing-v3 frames."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest
import torch

from sb3_worldmodel.models.world_model import init_world_model


def pytest_configure(config):
    """Under pytest-xdist each test process gets one torch thread (and so do the processes it starts), so that the
    test processes, one per core, do not oversubscribe the cores."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        os.environ["OMP_NUM_THREADS"] = "1"
        torch.set_num_threads(1)


SLOWEST_FIRST = ("test_pipeline.py", "test_faults.py", "test_parallel_ray.py", "test_pretrained.py", "test_agents.py")
"""Modules that take a minute or more: collected first. pytest-xdist (``--dist loadscope --no-loadscope-reorder``)
hands out whole modules in collection order, so these start first and the short modules fill in around them,
instead of one of them running last on one core while the other idles."""


def pytest_collection_modifyitems(config, items):
    def rank(item) -> int:
        name = item.path.name
        return SLOWEST_FIRST.index(name) if name in SLOWEST_FIRST else len(SLOWEST_FIRST)

    items.sort(key=rank)  # a stable sort: the order within each module, and among the others, stays


@pytest.fixture(scope="session")
def wm_path(tmp_path_factory) -> str:
    """An untrained world-model checkpoint (what `sb3-wm init-wm` writes)."""
    path = tmp_path_factory.mktemp("wm") / "world_model.pt"
    init_world_model(seed=0).save(path)
    return str(path)


@pytest.fixture(scope="session")
def car_frames() -> np.ndarray:
    """48 real CarRacing-v3 frames (96x96x3 uint8) from two seeded episodes with random actions."""
    frames = []
    for seed in (0, 1):
        env = gym.make("CarRacing-v3")
        env.reset(seed=seed)
        env.action_space.seed(seed)
        for step in range(74):
            frame, *_ = env.step(env.action_space.sample())
            if step >= 50:  # past the zoom-in at the start
                frames.append(frame)
        env.close()
    return np.stack(frames)


@pytest.fixture(scope="module")
def one_torch_thread():
    """Torch on one thread for a test module (as in the worker processes), restored afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
