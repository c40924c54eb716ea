"""
The World Models controller: a linear map a = W [z, h] + b (867 parameters for 288-d observations and 3
actions), trained with CMA-ES (pycma, ask/tell) on episode returns.

Candidates are scored in a long-lived pool of worker processes that each load the world model once
(:class:`~sb3_worldmodel.evaluate.EpisodeRunner`), or of Ray actors (``backend``, docs/scaling.md). A run
is a function of its seed: the episode seeds of generation g come from (seed, g), CMA-ES samples from its own
seeded generator (pickled with it), and the pickled state written after every generation lets a rerun continue
the very same run, on either backend.
"""

from __future__ import annotations

import csv
import math
import os
import pickle
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_worldmodel.agents import (
    AGENT_FILE,
    MODEL_FILES,
    SEED_LIMIT,
    TRAIN_SEED_BASE,
    CMAESConfig,
    check_resume,
    new_agent_info,
    read_agent_info,
    truncate_csv,
    write_json,
)
from sb3_worldmodel.checkpoint import atomic_write
from sb3_worldmodel.errors import UserError

if TYPE_CHECKING:
    from sb3_worldmodel.evaluate import BackendConfig

STATE_FILE = "es_state.pkl"
BEST_CANDIDATE_FILE = "best_candidate.npz"
STATE_VERSION = 1


def squash_actions(raw: np.ndarray) -> np.ndarray:
    """World Models' squashing: steering tanh in [-1, 1]; gas and brake (tanh + 1) / 2 in [0, 1]."""
    action = np.tanh(raw)
    action[..., 1:] = (action[..., 1:] + 1.0) / 2.0
    return action


class LinearController:
    """
    a = squash(W obs + b), with :func:`squash_actions`. Offers SB3's ``predict`` so ``evaluate_policy`` works on it.

    :param weight: W, shape (action_dim, obs_size)
    :param bias: b, shape (action_dim,)
    """

    def __init__(self, weight: np.ndarray, bias: np.ndarray) -> None:
        weight, bias = np.asarray(weight, dtype=np.float64), np.asarray(bias, dtype=np.float64)
        assert weight.ndim == 2 and bias.shape == (weight.shape[0],), (
            f"LinearController: weight must be (action_dim, obs_size) and bias (action_dim,), "
            f"got {weight.shape} and {bias.shape}"
        )
        self.weight, self.bias = weight, bias

    @property
    def obs_size(self) -> int:
        return self.weight.shape[1]

    @property
    def action_dim(self) -> int:
        return self.weight.shape[0]

    @staticmethod
    def n_params(obs_size: int = 288, action_dim: int = 3) -> int:
        """Size of the parameter vector: action_dim x (obs_size + 1) (867 for 288 and 3)."""
        return action_dim * (obs_size + 1)

    @classmethod
    def from_params(cls, params: np.ndarray, obs_size: int = 288, action_dim: int = 3) -> LinearController:
        """From a flat vector: W row by row, then b."""
        params = np.asarray(params, dtype=np.float64)
        expected = cls.n_params(obs_size, action_dim)
        assert params.shape == (expected,), (
            f"LinearController.from_params: expected {expected} parameters for obs {obs_size} and "
            f"{action_dim} actions, got shape {params.shape}"
        )
        split = action_dim * obs_size
        return cls(params[:split].reshape(action_dim, obs_size), params[split:])

    @property
    def params(self) -> np.ndarray:
        """The flat parameter vector (W row by row, then b)."""
        return np.concatenate([self.weight.ravel(), self.bias])

    def act(self, observation: np.ndarray) -> np.ndarray:
        """Actions (float32) for one observation (obs_size,) or a batch (N, obs_size)."""
        observation = np.asarray(observation, dtype=np.float64)
        assert observation.shape[-1] == self.obs_size and observation.ndim in (1, 2), (
            f"LinearController: expected observations of shape ({self.obs_size},) or (N, {self.obs_size}), "
            f"got {observation.shape}; wrap the env with the agent's world model (agent.wrap_env)"
        )
        return squash_actions(observation @ self.weight.T + self.bias).astype(np.float32)

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """SB3's ``model.predict``: (action, None). The controller is deterministic; the other arguments are unused."""
        return self.act(observation), None

    def save(self, path: str | os.PathLike) -> None:
        """Write ``weight`` and ``bias`` to an .npz file, atomically."""

        def write(tmp: str) -> None:
            with open(tmp, "wb") as file:  # a file object: np.savez would append ".npz" to a name
                np.savez(file, weight=self.weight, bias=self.bias)

        atomic_write(path, write)

    @classmethod
    def load(cls, path: str | os.PathLike) -> LinearController:
        """
        :raises UserError: missing or unreadable file
        """
        path = Path(path)
        if not path.is_file():
            raise UserError(f"controller '{path}': no such file")
        try:
            with np.load(path) as data:
                return cls(data["weight"], data["bias"])
        except (OSError, ValueError, KeyError, AssertionError) as exc:
            raise UserError(f"controller '{path}': not a controller file ({exc})") from None

    def __repr__(self) -> str:
        return f"LinearController(obs_size={self.obs_size}, action_dim={self.action_dim})"


def generation_seeds(seed: int, generation: int, trials: int) -> list[int]:
    """
    Episode seeds of generation ``generation`` (0-based) of run ``seed``: the same ``trials`` tracks for every
    candidate of the generation (common random numbers), in the training seed range [2_000_000, 2**31).
    """
    words = np.random.SeedSequence([seed, generation]).generate_state(trials, dtype=np.uint64)
    return [TRAIN_SEED_BASE + int(w % np.uint64(SEED_LIMIT - TRAIN_SEED_BASE)) for w in words]


class SeededNormal:
    """
    ``randn`` for pycma drawn from an own seeded generator, instead of the global ``np.random`` (which a pickle of
    the ES would not include): the ES pickles with its random state.

    :param seed: generator seed
    """

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, *shape: int) -> np.ndarray:
        return self.rng.standard_normal(shape)


def _resolve_workers(config: CMAESConfig, backend: BackendConfig | None = None) -> int | None:
    if backend is not None and backend.name != "process":
        if config.workers is not None and config.workers < 1:
            raise UserError(f"--workers must be >= 1 with --backend {backend.name}, got {config.workers}")
        return config.workers  # None: one Ray actor per cluster CPU, resolved once connected
    if config.workers is None:
        return max(1, min(os.cpu_count() or 1, config.popsize * config.trials))
    if config.workers < 0:
        raise UserError(f"--workers must be >= 0, got {config.workers}")
    return config.workers


def _append_csv(path: Path, header: list[str], row: list[Any]) -> None:
    new = not path.is_file() or path.stat().st_size == 0
    with open(path, "a", newline="") as file:
        writer = csv.writer(file)
        if new:
            writer.writerow(header)
        writer.writerow(row)


def _new_es(n_params: int, config: CMAESConfig, seed: int):
    import cma

    options = {
        "popsize": config.popsize,
        "randn": SeededNormal(seed),
        "verbose": -9,
        "verb_log": 0,  # no outcmaes/ files
        "verb_disp": 0,
    }
    return cma.CMAEvolutionStrategy(np.zeros(n_params), config.sigma0, options)


def train_cmaes(
    out_dir: str | os.PathLike,
    world_model: str | os.PathLike,
    config: CMAESConfig | None = None,
    seed: int = 0,
    progress_bar: bool = True,
    backend: BackendConfig | None = None,
) -> Path:
    """
    Train a linear controller with CMA-ES on the world-model env; rerunning on the same folder resumes the run.

    Each generation: ``popsize`` candidates x ``trials`` episodes on the generation's seeds, fitness = mean return;
    best, mean, worst return and sigma go to ``generations.csv`` and TensorBoard. Every ``eval_every`` generations
    (and after the last) the distribution mean plays the fixed selection seeds; the best is kept.

    :param out_dir: the agent folder
    :param world_model: world-model checkpoint
    :param config: CMA-ES settings (default: the paper's)
    :param seed: run seed (CMA-ES sampling and the episode seeds)
    :param progress_bar: show a progress bar
    :param backend: where candidates are scored (None: local worker processes, ``config.workers`` of them); the
        run is the same on every backend
    :return: the agent folder
    """
    from tqdm.auto import tqdm

    from sb3_worldmodel.evaluate import AgentSpec, make_runner
    from sb3_worldmodel.wrappers import load_world_model

    config = config or CMAESConfig()
    out = Path(out_dir)
    if config.popsize < 2 or config.trials < 1 or config.generations < 1 or config.sigma0 <= 0:
        raise UserError(
            "cmaes needs popsize >= 2, trials >= 1, generations >= 1 and sigma0 > 0; got "
            f"{config.popsize}, {config.trials}, {config.generations}, {config.sigma0}"
        )
    workers = _resolve_workers(config, backend)
    previous = check_resume(out, "cmaes", world_model)
    wm_config = load_world_model(world_model).config
    obs_size, action_dim = wm_config.obs_size, wm_config.action_dim
    n_params = LinearController.n_params(obs_size, action_dim)
    files = MODEL_FILES["cmaes"]

    state_path = out / STATE_FILE
    if previous is not None and state_path.is_file():
        state = _load_state(state_path, config, seed)
        if state["generation"] >= config.generations:
            print(f"{out}: already trained for {state['generation']} generations; nothing to do")
            return out
    else:
        state = {
            "version": STATE_VERSION,
            "es": _new_es(n_params, config, seed),
            "generation": 0,
            "best_score": -math.inf,
            "best_generation": None,
            "best_candidate_return": -math.inf,
            "env_frames": 0,
            "seed": seed,
            "popsize": config.popsize,
            "trials": config.trials,
            "sigma0": config.sigma0,
        }
    es, start = state["es"], state["generation"]
    info = new_agent_info(
        "cmaes",
        out,
        config,
        seed,
        world_model,
        extra_seeds={"train": "generation g: sb3_worldmodel.controller.generation_seeds(seed, g, trials)"},
    )
    info["controller"] = {"obs_size": obs_size, "action_dim": action_dim, "n_params": n_params}
    if previous is not None:
        info["created"] = previous.get("created", info["created"])
    info["progress"] = _progress(state)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / AGENT_FILE, info)
    for name in ("generations.csv", "selection.csv"):
        truncate_csv(out / name, "generation", start)

    from torch.utils.tensorboard import SummaryWriter

    tb = SummaryWriter(str(out / "tb"), purge_step=start + 1 if start else None)
    selection_seeds = info["seeds"]["selection"]
    spec = AgentSpec(
        world_model=str(Path(world_model).resolve()),
        fast_env=config.fast_env,
        max_episode_steps=config.max_episode_steps,
    )
    bar = tqdm(total=config.generations, initial=start, desc="cmaes", unit="gen", disable=not progress_bar)
    try:
        with make_runner(spec, workers, backend=backend, max_workers=config.popsize * config.trials) as runner:
            for generation in range(start, config.generations):
                began = time.perf_counter()
                solutions = es.ask()
                seeds = generation_seeds(seed, generation, config.trials)
                returns, lengths = runner.run(seeds, params=solutions)
                state["env_frames"] = state.get("env_frames", 0) + int(lengths.sum())
                fitness = returns.mean(axis=1)
                es.tell(solutions, (-fitness).tolist())  # cma minimises
                done = generation + 1
                best_index = int(np.argmax(fitness))
                if fitness[best_index] > state["best_candidate_return"]:
                    state["best_candidate_return"] = float(fitness[best_index])
                    LinearController.from_params(solutions[best_index], obs_size, action_dim).save(
                        out / BEST_CANDIDATE_FILE
                    )
                mean_controller = LinearController.from_params(np.asarray(es.mean), obs_size, action_dim)
                mean_controller.save(out / files["last"])
                row = [done, float(fitness.max()), float(fitness.mean()), float(fitness.min()), float(es.sigma)]
                _append_csv(
                    out / "generations.csv",
                    ["generation", "best", "mean", "worst", "sigma", "seconds"],
                    [*row, round(time.perf_counter() - began, 3)],
                )
                for tag, value in zip(("best_return", "mean_return", "worst_return", "sigma"), row[1:], strict=True):
                    tb.add_scalar(f"cmaes/{tag}", value, done)
                if done % config.eval_every == 0 or done == config.generations:
                    scores, lengths = runner.run(selection_seeds, params=[mean_controller.params])
                    scores = scores[0]
                    state["env_frames"] += int(lengths.sum())
                    if scores.mean() > state["best_score"]:
                        state["best_score"], state["best_generation"] = float(scores.mean()), done
                        mean_controller.save(out / files["best"])
                    _append_csv(
                        out / "selection.csv",
                        ["generation", "mean", "std", "min", "max", "best"],
                        [
                            done,
                            float(scores.mean()),
                            float(scores.std()),
                            float(scores.min()),
                            float(scores.max()),
                            state["best_score"],
                        ],
                    )
                    tb.add_scalar("eval/mean_return", float(scores.mean()), done)
                    tb.add_scalar("eval/best_return", state["best_score"], done)
                tb.flush()
                state["generation"] = done
                atomic_write(state_path, lambda tmp: Path(tmp).write_bytes(pickle.dumps(state)))
                bar.update(1)
                bar.set_postfix(best=f"{row[1]:.1f}", mean=f"{row[2]:.1f}", sigma=f"{row[4]:.3f}")
    finally:
        bar.close()
        tb.close()
    info = read_agent_info(out)
    info["status"] = "done"
    info["progress"] = _progress(state)
    info["env_frames"] = state.get("env_frames", 0)
    write_json(out / AGENT_FILE, info)
    return out


def _progress(state: dict[str, Any]) -> dict[str, Any]:
    best = state["best_score"]
    return {
        "generations": state["generation"],
        "best_score": None if best == -math.inf else best,
        "best_generation": state["best_generation"],
        "env_frames": state.get("env_frames", 0),
    }


def _load_state(path: Path, config: CMAESConfig, seed: int) -> dict[str, Any]:
    try:
        state = pickle.loads(path.read_bytes())
    except Exception as exc:  # a damaged pickle raises many kinds
        raise UserError(f"CMA-ES state '{path}': unreadable ({exc}); delete it to start the run afresh") from None
    if not isinstance(state, dict) or state.get("version") != STATE_VERSION:
        raise UserError(f"CMA-ES state '{path}': not a state this sb3-worldmodel wrote")
    fixed: Sequence[tuple[str, Any]] = (
        ("seed", seed),
        ("popsize", config.popsize),
        ("trials", config.trials),
        ("sigma0", config.sigma0),
    )
    for key, value in fixed:
        if state[key] != value:
            raise UserError(
                f"--out '{path.parent}': the run there has {key} {state[key]}, not {value}; "
                f"rerun with the same {key} to resume it, or choose another --out"
            )
    return state
