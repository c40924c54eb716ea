"""`--backend ray`: the process backend's results, dead actors and timeouts retried, Ray never imported by the core."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pytest

ray = pytest.importorskip("ray")

from sb3_worldmodel import cli  # noqa: E402
from sb3_worldmodel.agents import AgentSpec, LinearController, load_config, make_runner, train_cmaes  # noqa: E402
from sb3_worldmodel.agents.episodes import RayEpisodeRunner  # noqa: E402
from sb3_worldmodel.data import CollectConfig, Rollout, collect_rollouts, read_manifest, rollout_name  # noqa: E402
from sb3_worldmodel.errors import UserError  # noqa: E402
from sb3_worldmodel.parallel import BackendConfig  # noqa: E402
from sb3_worldmodel.parallel.ray import RayTaskFailedError, check_address  # noqa: E402

# Ray workers cannot import this test module: ship its classes (the failing specs below) by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

RAY = BackendConfig("ray")
CMAES_TEST_CONFIG = {"max_episode_steps": 50, "eval_episodes": 2, "eval_every": 1, "sigma0": 1.0, "popsize": 4}


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    """A 2-CPU local Ray instance for the module; runners reuse it (and leave it running)."""
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield
    ray.shutdown()


class _DieOnce(gym.Wrapper):
    """Kills its worker process at step ``at`` of the first episode that gets there while ``flag`` exists."""

    def __init__(self, env: gym.Env, flag: str, at: int = 10) -> None:
        super().__init__(env)
        self.flag, self.at, self.steps = flag, at, 0

    def reset(self, **kwargs):
        self.steps = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        self.steps += 1
        if self.steps == self.at:
            try:
                os.remove(self.flag)  # exactly one worker wins the flag
            except FileNotFoundError:
                pass
            else:
                os._exit(1)
        return self.env.step(action)


class _Hang(gym.Wrapper):
    """Hangs at step 3 of every episode."""

    def step(self, action):
        if getattr(self, "steps", 0) == 2:
            time.sleep(3600)
        self.steps = getattr(self, "steps", 0) + 1
        return self.env.step(action)


@dataclass(frozen=True)
class _FailingSpec(AgentSpec):
    """An AgentSpec whose env dies once (``flag``) or hangs (``hang``)."""

    flag: str = ""
    hang: bool = False

    def build(self):
        agent, env = super().build()
        return agent, (_Hang(env) if self.hang else _DieOnce(env, self.flag))


def _wait_until_dead(actor) -> None:
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            ray.get(actor.ready.remote(), timeout=30)
        except ray.exceptions.RayActorError:
            return
        time.sleep(0.05)
    raise AssertionError("the killed actor still answers")


def _params(n: int) -> list[np.ndarray]:
    return [np.random.default_rng(i).normal(size=867) for i in range(n)]


def _rows(path, drop=("seconds",)):
    with open(path, newline="") as file:
        return [{k: v for k, v in row.items() if k not in drop} for row in csv.DictReader(file)]


def test_cmaes_on_ray_equals_process_backend(wm_path, tmp_path):
    """2 generations, popsize 4: the same CSVs, controllers and frame count as the (in-process) process backend."""
    process, on_ray = tmp_path / "process", tmp_path / "ray"
    config = load_config("cmaes", CMAES_TEST_CONFIG, generations=2, workers=0)
    train_cmaes(process, wm_path, config, seed=1, progress_bar=False)
    config = load_config("cmaes", CMAES_TEST_CONFIG, generations=2, workers=2)
    train_cmaes(on_ray, wm_path, config, seed=1, progress_bar=False, backend=RAY)
    for name in ("generations.csv", "selection.csv"):
        assert _rows(process / name) == _rows(on_ray / name)
    assert float(_rows(on_ray / "generations.csv")[0]["best"]) != float(_rows(on_ray / "generations.csv")[0]["worst"])
    for name in ("controller.npz", "best_model.npz", "best_candidate.npz"):
        np.testing.assert_array_equal(
            LinearController.load(process / name).params, LinearController.load(on_ray / name).params
        )
    info = [json.loads((folder / "agent.json").read_text()) for folder in (process, on_ray)]
    assert info[0]["env_frames"] == info[1]["env_frames"] == 2 * 4 * 50 + 2 * 2 * 50


def test_actor_killed_mid_generation_is_retried(wm_path, tmp_path):
    """A worker dies mid-episode (and one is killed between runs): the tasks rerun elsewhere, results unchanged."""
    seeds, params = [3, 4], _params(4)
    with make_runner(AgentSpec(world_model=wm_path, max_episode_steps=30), 0) as runner:
        expected = runner.run(seeds, params=params)
    flag = tmp_path / "die"
    flag.touch()
    spec = _FailingSpec(world_model=wm_path, max_episode_steps=30, flag=str(flag))
    with RayEpisodeRunner(spec, 2, RAY) as runner:
        returns, lengths = runner.run(seeds, params=params)
        assert not flag.exists() and runner.pool.retries == 1  # one worker died, its episode ran again
        np.testing.assert_array_equal(returns, expected[0])
        np.testing.assert_array_equal(lengths, expected[1])

        actor = next(slot.actor for slot in runner.pool.slots if slot.ready)  # one that would get the next task
        ray.kill(actor, no_restart=False)  # as `ray stop` on its node would
        _wait_until_dead(actor)
        returns, _ = runner.run(seeds, params=params)
        assert runner.pool.retries == 2
        np.testing.assert_array_equal(returns, expected[0])


def test_timeouts_are_retried_then_name_the_task(wm_path):
    spec = _FailingSpec(world_model=wm_path, max_episode_steps=30, hang=True)
    backend = BackendConfig("ray", task_timeout=1.0, max_attempts=2)
    with RayEpisodeRunner(spec, 1, backend) as runner, pytest.raises(RayTaskFailedError) as info:
        runner.run([11], params=_params(1))
    assert str(info.value) == (
        "candidate 0 on episode seed 11: failed 2 times on Ray workers; last: timed out after 1 s (task_timeout)"
    )


def test_worker_errors_are_not_retried_and_keep_their_type(tmp_path):
    spec = AgentSpec(world_model=str(tmp_path / "missing.pt"))
    with (
        pytest.raises(UserError, match=r"^starting a Ray worker: .*missing\.pt"),
        RayEpisodeRunner(spec, 1, RAY) as runner,
    ):
        runner.run([1])


def test_unreachable_cluster_fails_fast(monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    start = time.monotonic()
    with pytest.raises(UserError, match=r"^ray_address 127\.0\.0\.1:1: no Ray cluster answers at [\d.]+:1 "):
        check_address("127.0.0.1:1")
    assert time.monotonic() - start < 10
    check_address(None)  # a local instance: nothing to check


def test_collect_on_ray_equals_process_backend(tmp_path):
    def collect(out, backend, workers):
        config = CollectConfig(str(out), 2, workers, max_steps=30, seed=5, progress=False, backend=backend)
        return collect_rollouts(config)

    collect(tmp_path / "process", None, 1)
    summary = collect(tmp_path / "ray", RAY, 2)
    assert summary.collected == 2 and summary.workers == 2 and summary.bytes > 0
    for seed in (5, 6):
        a, b = (Rollout.load(tmp_path / folder / rollout_name(seed)) for folder in ("process", "ray"))
        for key in ("frames", "actions", "rewards", "terminated", "truncated"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    assert read_manifest(tmp_path / "process") == read_manifest(tmp_path / "ray")
    assert collect(tmp_path / "ray", RAY, 2).skipped == 2  # resumes like the process backend


def test_cli_flags(wm_path, tmp_path, capsys):
    agent = tmp_path / "agent"
    argv = ["train", "cmaes", "--wm", wm_path, "--out", str(agent), "--generations", "1", "--popsize", "3"]
    cli.main(
        [*argv, "--max-steps", "20", "--backend", "ray", "--workers", "2", "--task-timeout", "60", "--no-progress"]
    )
    assert json.loads((agent / "agent.json").read_text())["status"] == "done"

    base = ["evaluate", str(agent), "--episodes", "3", "--max-steps", "20"]
    cli.main([*base, "--workers", "0", "--out", str(tmp_path / "process.json")])
    cli.main([*base, "--backend", "ray", "--out", str(tmp_path / "ray.json")])
    process, on_ray = (json.loads((tmp_path / f"{name}.json").read_text()) for name in ("process", "ray"))
    assert process["returns"] == on_ray["returns"] and on_ray["backend"] == "ray" and on_ray["workers"] == 2
    capsys.readouterr()

    for args, message in (
        (
            [*base, "--ray-address", "auto"],
            "sb3-wm evaluate: error: ray_address is for backend ray, not process",
        ),
        ([*base, "--backend", "ray", "--workers", "0"], "with backend ray give workers >= 1 or None"),
        (["train", "ppo", "--wm", wm_path, "--out", str(tmp_path / "x"), "--backend", "ray"], "--backend is for cmaes"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            cli.main(args)
        assert exit_info.value.code == 2
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err


def test_core_never_imports_ray_and_asks_to_install_it(wm_path, tmp_path):
    """Process backend: no `import ray`. Without Ray, `--backend ray` is a one-line error with the install hint."""
    script = textwrap.dedent(
        f"""
        import sys
        import sb3_worldmodel
        from sb3_worldmodel import cli
        from sb3_worldmodel.data import CollectConfig, collect_rollouts
        from sb3_worldmodel.agents import AgentSpec, make_runner

        with make_runner(AgentSpec(world_model={wm_path!r}, max_episode_steps=5), 1) as runner:
            runner.run([1, 2], params=[[0.0] * 867])
        collect_rollouts(CollectConfig({str(tmp_path / "data")!r}, rollouts=1, workers=1, max_steps=5, progress=False))
        assert "ray" not in sys.modules, "the process backend imported ray"

        sys.modules["ray"] = None  # as if Ray were not installed: `import ray` raises ImportError
        cli.main(["collect", "--out", {str(tmp_path / "data2")!r}, "--rollouts", "1", "--backend", "ray"])
        """
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().splitlines()[-1] == (
        'sb3-wm collect: error: backend ray needs Ray, which is not installed: pip install -e ".[ray]"'
    )


def test_study_on_ray_runs_one_task_per_run_and_equals_local(wm_path, tmp_path):
    import torch

    from sb3_worldmodel.study import StudyConfig, run_study

    recipe = tmp_path / "tiny.yaml"
    recipe.write_text("algo: cmaes\nmax_episode_steps: 20\neval_episodes: 1\npopsize: 3\nsigma0: 1.0\nworkers: 0\n")
    common = {"world_model": wm_path, "runs": 3, "episodes": 2, "eval_max_episode_steps": 30, "eval_workers": 0}
    common |= {"overrides": {"generations": 1}, "progress_bar": False}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in a Ray actor: the same float sums, the same episodes
    try:
        local, _ = run_study(StudyConfig(str(recipe), str(tmp_path / "local"), **common), command="local")
    finally:
        torch.set_num_threads(threads)
    on_ray, path = run_study(StudyConfig(str(recipe), str(tmp_path / "ray"), backend="ray", **common), command="ray")
    assert [r["seed"] for r in on_ray["runs"]] == [0, 1, 2]  # three runs on two actors
    assert [r["returns"] for r in on_ray["runs"]] == [r["returns"] for r in local["runs"]]
    assert [r["model_sha256"] for r in on_ray["runs"]] == [r["model_sha256"] for r in local["runs"]]
    assert on_ray["summary"] == local["summary"] and json.loads(path.read_text())["command"] == "ray"
