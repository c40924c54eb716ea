"""
CMA-ES (pycma, ask/tell) on the World Models controller a = W [z, h] + b (:mod:`.controller`), on episode returns.

Candidates are scored in a long-lived pool of worker processes that each load the world model once
(:class:`~sb3_worldmodel.agents.episodes.EpisodeRunner`), or of Ray actors (``backend``, docs/scaling.md). A run
is a function of its seed: the episode seeds of generation g come from (seed, g), CMA-ES samples from its own
seeded generator (pickled with it), and the pickled state written after every generation lets a rerun continue
the very same run, on either backend.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import math
import os
import pickle
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_worldmodel.agents.configs import CMAESConfig
from sb3_worldmodel.agents.controller import LEGACY_SQUASH, LinearController
from sb3_worldmodel.agents.dream import DreamRunner
from sb3_worldmodel.agents.episodes import AgentSpec, make_runner
from sb3_worldmodel.agents.folder import (
    AGENT_FILE,
    SEED_LIMIT,
    TRAIN_SEED_BASE,
    check_resume,
    new_agent_info,
    read_agent_info,
    truncate_csv,
)
from sb3_worldmodel.agents.lockstep import batch_slices
from sb3_worldmodel.agents.registry import CMAES, Algorithm
from sb3_worldmodel.dream import DreamConfig
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import atomic_write, write_json
from sb3_worldmodel.parallel.backend import BackendConfig, available_cpus
from sb3_worldmodel.wrappers import load_world_model

STATE_FILE = "es_state.pkl"
BEST_CANDIDATE_FILE = "best_candidate.npz"
STATE_VERSION = 1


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
            raise UserError(f"workers must be >= 1 with backend {backend.name}, got {config.workers}")
        return config.workers  # None: one Ray actor per cluster CPU, resolved once connected
    if config.workers is None:
        return max(1, min(available_cpus(), _batches(config.popsize * config.trials, config)))
    if config.workers < 0:
        raise UserError(f"workers must be >= 0, got {config.workers}")
    return config.workers


def _batches(episodes: int, config: CMAESConfig) -> int:
    """How many lock-step batches a runner splits ``episodes`` into: the most workers it can keep busy."""
    return len(batch_slices(episodes, config.batch_episodes))


def _append_csv(path: Path, header: list[str], row: list[Any]) -> None:
    """Append ``row`` under ``header``; to a file begun by an older version, only the columns its header has."""
    new = not path.is_file() or path.stat().st_size == 0
    if not new:
        with open(path, newline="") as file:
            existing = next(csv.reader(file), header)
        if existing != header:
            values = dict(zip(header, row, strict=True))
            header, row = existing, [values.get(name) for name in existing]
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


def train_cmaes_algorithm(
    algorithm: Algorithm,
    out_dir: Path,
    world_model: str | os.PathLike,
    config: CMAESConfig,
    *,
    seed: int,
    device: Any,
    progress_bar: bool,
    backend: BackendConfig | None,
    dream: DreamConfig | None,
) -> Path:
    """:meth:`Algorithm.train <sb3_worldmodel.agents.registry.Algorithm.train>` of CMA-ES: :func:`train_cmaes`.
    ``device`` is not used: the workers run their world models on the CPU."""
    return train_cmaes(out_dir, world_model, config, seed=seed, progress_bar=progress_bar, backend=backend, dream=dream)


def train_cmaes(
    out_dir: str | os.PathLike,
    world_model: str | os.PathLike,
    config: CMAESConfig | None = None,
    seed: int = 0,
    progress_bar: bool = True,
    backend: BackendConfig | None = None,
    dream: DreamConfig | None = None,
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
    :param dream: score the candidates inside the MDN-RNN's dream (:mod:`sb3_worldmodel.agents.dream`) instead of
        the real env; model selection still plays the real selection tracks, and ``env_frames`` counts only real
        frames (selection episodes and the dreams' fresh first frames), ``dream_steps`` the dreamt ones
    :return: the agent folder
    """
    from tqdm.auto import tqdm

    config = config or CMAESConfig()
    out = Path(out_dir)
    # pycma fails from the second generation on with 2 candidates (its step-size injection needs more)
    if config.popsize < 3 or config.trials < 1 or config.generations < 1 or config.sigma0 <= 0:
        raise UserError(
            "cmaes needs popsize >= 3, trials >= 1, generations >= 1 and sigma0 > 0; got "
            f"{config.popsize}, {config.trials}, {config.generations}, {config.sigma0}"
        )
    workers = _resolve_workers(config, backend)
    previous = check_resume(out, CMAES.name, world_model)
    wm_config = load_world_model(world_model).config
    obs_size, action_dim = wm_config.obs_size, wm_config.action_dim
    n_params = LinearController.n_params(obs_size, action_dim)
    files = CMAES.model_files

    state_path = out / STATE_FILE
    if previous is not None and state_path.is_file():
        state = _load_state(state_path, config, seed, dream)
        if state["generation"] >= config.generations:
            print(f"{out}: already trained for {state['generation']} generations; nothing to do")
            _mark_done(out, state, dream)  # a run killed after its last generation's state was saved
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
            "env_steps": 0,
            "seed": seed,
            "popsize": config.popsize,
            "trials": config.trials,
            "sigma0": config.sigma0,
            "squash": config.squash,
            "no_progress_patience": config.no_progress_patience,
            "skipped_tile_penalty": config.skipped_tile_penalty,
            "batch_episodes": config.batch_episodes,
            "dream": None if dream is None else dream.to_dict(),
            "dream_steps": 0,
        }
    es, start = state["es"], state["generation"]
    info = new_agent_info(
        "cmaes",
        out,
        config,
        seed,
        world_model,
        extra_seeds={"train": "generation g: sb3_worldmodel.agents.cmaes.generation_seeds(seed, g, trials)"},
    )
    info["controller"] = {"obs_size": obs_size, "action_dim": action_dim, "n_params": n_params}
    info["dream"] = None if dream is None else dream.to_dict()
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
        squash=config.squash,
        no_progress_patience=config.no_progress_patience,
        skipped_tile_penalty=config.skipped_tile_penalty,
        batch_episodes=config.batch_episodes,
    )
    dreaming = (
        contextlib.nullcontext(None)
        if dream is None
        else DreamRunner(world_model, dream, config.fast_env, config.squash)
    )
    bar = tqdm(total=config.generations, initial=start, desc="cmaes", unit="gen", disable=not progress_bar)
    try:
        with contextlib.ExitStack() as stack:
            runner = stack.enter_context(
                make_runner(
                    spec, workers, backend=backend, max_workers=_batches(config.popsize * config.trials, config)
                )
            )
            dreams = stack.enter_context(dreaming)
            selector = runner  # model selection plays CarRacing's own episodes, never the training-only cut
            if config.no_progress_patience is not None or config.skipped_tile_penalty:
                plain = dataclasses.replace(spec, no_progress_patience=None, skipped_tile_penalty=0.0)
                selector = stack.enter_context(
                    make_runner(plain, workers, backend=backend, max_workers=_batches(config.eval_episodes, config))
                )
            for generation in range(start, config.generations):
                began = time.perf_counter()
                solutions = es.ask()
                seeds = generation_seeds(seed, generation, config.trials)
                if dreams is None:
                    returns, lengths = runner.run(seeds, params=solutions)
                    frames = int(lengths.sum())
                else:
                    real_before = dreams.real_frames
                    returns, lengths = dreams.run(seeds, params=solutions)
                    state["dream_steps"] += int(lengths.sum())
                    frames = dreams.real_frames - real_before
                state["env_frames"] = state.get("env_frames", 0) + frames
                if state.get("env_steps") is not None:  # None: resumed from a state written before it was counted
                    state["env_steps"] += frames
                fitness = returns.mean(axis=1)
                es.tell(solutions, (-fitness).tolist())  # cma minimises
                done = generation + 1
                best_index = int(np.argmax(fitness))
                if fitness[best_index] > state["best_candidate_return"]:
                    state["best_candidate_return"] = float(fitness[best_index])
                    LinearController.from_params(solutions[best_index], obs_size, action_dim, config.squash).save(
                        out / BEST_CANDIDATE_FILE
                    )
                mean_controller = LinearController.from_params(np.asarray(es.mean), obs_size, action_dim, config.squash)
                mean_controller.save(out / files["last"])
                row = [done, float(fitness.max()), float(fitness.mean()), float(fitness.min()), float(es.sigma)]
                env_steps = state.get("env_steps")
                _append_csv(
                    out / "generations.csv",
                    ["generation", "best", "mean", "worst", "sigma", "seconds", "env_steps"],
                    [*row, round(time.perf_counter() - began, 3), env_steps],
                )
                for tag, value in zip(("best_return", "mean_return", "worst_return", "sigma"), row[1:], strict=True):
                    tb.add_scalar(f"cmaes/{tag}", value, done)
                if done % config.eval_every == 0 or done == config.generations:
                    scores, lengths = selector.run(selection_seeds, params=[mean_controller.params])
                    scores = scores[0]
                    state["env_frames"] += int(lengths.sum())
                    if scores.mean() > state["best_score"]:
                        state["best_score"], state["best_generation"] = float(scores.mean()), done
                        mean_controller.save(out / files["best"])
                    _append_csv(
                        out / "selection.csv",
                        ["generation", "mean", "std", "min", "max", "best", "env_steps"],
                        [
                            done,
                            float(scores.mean()),
                            float(scores.std()),
                            float(scores.min()),
                            float(scores.max()),
                            state["best_score"],
                            env_steps,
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
    _mark_done(out, state, dream)
    return out


def _mark_done(out: Path, state: dict[str, Any], dream: DreamConfig | None) -> None:
    """Record the finished run's progress and frame count in agent.json."""
    info = read_agent_info(out)
    info["status"] = "done"
    info["progress"] = _progress(state)
    info["env_frames"] = state.get("env_frames", 0)
    if dream is not None:
        info["dream_steps"] = state["dream_steps"]
    write_json(out / AGENT_FILE, info)


def _progress(state: dict[str, Any]) -> dict[str, Any]:
    best = state["best_score"]
    return {
        "generations": state["generation"],
        "best_score": None if best == -math.inf else best,
        "best_generation": state["best_generation"],
        "env_frames": state.get("env_frames", 0),
        **({"dream_steps": state["dream_steps"]} if state.get("dream") is not None else {}),
    }


def _load_state(path: Path, config: CMAESConfig, seed: int, dream: DreamConfig | None) -> dict[str, Any]:
    try:
        state = pickle.loads(path.read_bytes())
    except Exception as exc:  # a damaged pickle raises many kinds
        raise UserError(f"CMA-ES state '{path}': unreadable ({exc}); delete it to start the run afresh") from None
    if not isinstance(state, dict) or state.get("version") != STATE_VERSION:
        raise UserError(f"CMA-ES state '{path}': not a state this sb3-worldmodel wrote")
    state.setdefault("squash", LEGACY_SQUASH)  # a state written before the squashing was a setting
    state.setdefault("no_progress_patience", None)
    state.setdefault("batch_episodes", 1)  # written before episodes were batched
    state.setdefault("skipped_tile_penalty", 0.0)
    state.setdefault("env_steps", None)  # written before training-episode frames were counted apart: unknown
    fixed: Sequence[tuple[str, Any]] = (
        ("seed", seed),
        ("popsize", config.popsize),
        ("trials", config.trials),
        ("sigma0", config.sigma0),
        ("squash", config.squash),
        ("no_progress_patience", config.no_progress_patience),
        ("batch_episodes", config.batch_episodes),
        ("skipped_tile_penalty", config.skipped_tile_penalty),
        ("dream", None if dream is None else dream.to_dict()),
    )
    for key, value in fixed:
        if state.get(key) != value:
            raise UserError(
                f"out_dir '{path.parent}': the run there has {key} {state[key]}, not {value}; "
                f"rerun with the same {key} to resume it, or choose another out_dir"
            )
    return state
