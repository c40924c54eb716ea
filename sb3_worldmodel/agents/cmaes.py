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
from pathlib import Path
from typing import Any

import numpy as np

from sb3_worldmodel.agents.configs import CMAESConfig
from sb3_worldmodel.agents.controller import LinearController
from sb3_worldmodel.agents.dream import DreamRunner
from sb3_worldmodel.agents.episodes import AgentSpec, make_runner
from sb3_worldmodel.agents.folder import SEED_LIMIT, TRAIN_SEED_BASE, RunFolder
from sb3_worldmodel.agents.lockstep import batch_slices
from sb3_worldmodel.agents.registry import CMAES, Algorithm
from sb3_worldmodel.dream import DreamConfig
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import atomic_write
from sb3_worldmodel.parallel.backend import BackendConfig, available_cpus
from sb3_worldmodel.wrappers import load_world_model

STATE_FILE = "es_state.pkl"
BEST_CANDIDATE_FILE = "best_candidate.npz"
STATE_VERSION = 2
"""The format of ``es_state.pkl`` (:class:`CMAESState`); 1 was a dict of release 0.1."""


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
    """Append ``row``, under ``header`` when the file is new."""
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
    _check_config(config)
    workers = _resolve_workers(config, backend)
    folder = RunFolder(out_dir, CMAES.name, world_model)
    wm_config = load_world_model(world_model).config
    shape = (wm_config.obs_size, wm_config.action_dim)
    n_params = LinearController.n_params(*shape)
    state_path = folder.path / STATE_FILE
    settings = _resume_settings(config, seed, dream)
    if folder.previous is not None and state_path.is_file():
        state = CMAESState.load(state_path, settings)
        if state.generation >= config.generations:
            print(f"{folder.path}: already trained for {state.generation} generations; nothing to do")
            _finish(folder, state)  # a run killed after its last generation's state was saved
            return folder.path
    else:
        state = CMAESState(_new_es(n_params, config, seed), settings)
    start = state.generation
    info = folder.start(
        config,
        seed,
        state.progress(),
        logs={"generations.csv": "generation", "selection.csv": "generation"},
        done=start,
        extra_seeds={"train": "generation g: sb3_worldmodel.agents.cmaes.generation_seeds(seed, g, trials)"},
        controller={"obs_size": shape[0], "action_dim": shape[1], "n_params": n_params},
        dream=settings["dream"],
    )

    from torch.utils.tensorboard import SummaryWriter

    spec = AgentSpec(
        world_model=str(Path(world_model).resolve()),
        fast_env=config.fast_env,
        max_episode_steps=config.max_episode_steps,
        squash=config.squash,
        no_progress_patience=config.no_progress_patience,
        skipped_tile_penalty=config.skipped_tile_penalty,
        batch_episodes=config.batch_episodes,
    )
    log = _GenerationLog(folder.path, SummaryWriter(str(folder.path / "tb"), purge_step=start + 1 if start else None))
    bar = tqdm(total=config.generations, initial=start, desc="cmaes", unit="gen", disable=not progress_bar)
    try:
        with contextlib.ExitStack() as stack:
            scorer = _Scorer(stack, spec, config, workers, backend, world_model, dream)
            for generation in range(start, config.generations):
                mean_controller = _generation(state, scorer, config, seed, generation, shape, folder.path, log)
                if state.generation % config.eval_every == 0 or state.generation == config.generations:
                    _select(state, scorer, mean_controller, info["seeds"]["selection"], folder.path, log)
                log.tb.flush()
                state.save(state_path)
                bar.update(1)
                bar.set_postfix(best=f"{log.row[1]:.1f}", mean=f"{log.row[2]:.1f}", sigma=f"{log.row[4]:.3f}")
    finally:
        bar.close()
        log.close()
    _finish(folder, state)
    return folder.path


def _check_config(config: CMAESConfig) -> None:
    # pycma fails from the second generation on with 2 candidates (its step-size injection needs more)
    if config.popsize < 3 or config.trials < 1 or config.generations < 1 or config.sigma0 <= 0:
        raise UserError(
            "cmaes needs popsize >= 3, trials >= 1, generations >= 1 and sigma0 > 0; got "
            f"{config.popsize}, {config.trials}, {config.generations}, {config.sigma0}"
        )


def _resume_settings(config: CMAESConfig, seed: int, dream: DreamConfig | None) -> dict[str, Any]:
    """The settings a resumed run must share with the one it continues (the rest may change, e.g. generations)."""
    return {
        "seed": seed,
        "popsize": config.popsize,
        "trials": config.trials,
        "sigma0": config.sigma0,
        "squash": config.squash,
        "no_progress_patience": config.no_progress_patience,
        "batch_episodes": config.batch_episodes,
        "skipped_tile_penalty": config.skipped_tile_penalty,
        "dream": None if dream is None else dream.to_dict(),
    }


@dataclasses.dataclass
class CMAESState:
    """Everything a CMA-ES run resumes from, pickled to ``es_state.pkl`` after every generation."""

    es: Any
    """pycma's ``CMAEvolutionStrategy``, its random generator inside (:class:`SeededNormal`)."""
    settings: dict[str, Any]
    """The settings a resumed run must share (:func:`_resume_settings`)."""
    generation: int = 0
    """Generations done."""
    best_score: float = -math.inf
    """The best model-selection mean so far."""
    best_generation: int | None = None
    """The generation it came from."""
    best_candidate_return: float = -math.inf
    """The best candidate's fitness so far (``best_candidate.npz``)."""
    env_frames: int = 0
    """Real env frames: training episodes, selection episodes and (dreaming) the dreams' fresh first frames."""
    env_steps: int = 0
    """The candidates' episode steps (selection apart): the x axis of the learning curves."""
    dream_steps: int = 0
    """Dreamt steps (training in the dream)."""
    version: int = STATE_VERSION
    """The format of this state; a state of another version is refused, not converted."""

    @classmethod
    def load(cls, path: Path, settings: dict[str, Any]) -> CMAESState:
        """
        :raises UserError: unreadable, of another format version, or of a run with other ``settings``
        """
        try:
            state = pickle.loads(path.read_bytes())
        except Exception as exc:  # a damaged pickle raises many kinds
            raise UserError(f"CMA-ES state '{path}': unreadable ({exc}); delete it to start the run afresh") from None
        if not isinstance(state, cls) or state.version != STATE_VERSION:
            raise UserError(
                f"CMA-ES state '{path}': not of this sb3-worldmodel's state format {STATE_VERSION}; delete it to "
                "start the run afresh"
            )
        for key, value in settings.items():
            if state.settings.get(key) != value:
                raise UserError(
                    f"out_dir '{path.parent}': the run there has {key} {state.settings.get(key)}, not {value}; "
                    f"rerun with the same {key} to resume it, or choose another out_dir"
                )
        return state

    def save(self, path: Path) -> None:
        atomic_write(path, lambda tmp: Path(tmp).write_bytes(pickle.dumps(self)))

    def progress(self) -> dict[str, Any]:
        """agent.json's ``progress``."""
        return {
            "generations": self.generation,
            "best_score": None if self.best_score == -math.inf else self.best_score,
            "best_generation": self.best_generation,
            "env_frames": self.env_frames,
            **({"dream_steps": self.dream_steps} if self.settings["dream"] is not None else {}),
        }


class _Scorer:
    """Where a run's episodes are played: its candidates (the real env or the dream) and its selection checks."""

    def __init__(self, stack, spec, config, workers, backend, world_model, dream) -> None:
        self.runner = stack.enter_context(
            make_runner(spec, workers, backend=backend, max_workers=_batches(config.popsize * config.trials, config))
        )
        self.dreams = (
            None
            if dream is None
            else stack.enter_context(DreamRunner(world_model, dream, config.fast_env, config.squash))
        )
        self.selector = self.runner  # model selection plays CarRacing's own episodes, never the training-only cut
        if config.no_progress_patience is not None or config.skipped_tile_penalty:
            plain = dataclasses.replace(spec, no_progress_patience=None, skipped_tile_penalty=0.0)
            self.selector = stack.enter_context(
                make_runner(plain, workers, backend=backend, max_workers=_batches(config.eval_episodes, config))
            )

    def candidates(self, seeds: list[int], solutions: list[np.ndarray], state: CMAESState) -> np.ndarray:
        """Each candidate's returns on ``seeds``; the frames and dreamt steps counted into ``state``."""
        if self.dreams is None:
            returns, lengths = self.runner.run(seeds, params=solutions)
            frames = int(lengths.sum())
        else:
            real_before = self.dreams.real_frames
            returns, lengths = self.dreams.run(seeds, params=solutions)
            state.dream_steps += int(lengths.sum())
            frames = self.dreams.real_frames - real_before
        state.env_frames += frames
        state.env_steps += frames
        return returns


def _generation(state, scorer, config, seed, generation, shape, out: Path, log) -> LinearController:
    """One ask/tell step of the run; the best candidate so far and the new mean written; the mean returned."""
    began = time.perf_counter()
    solutions = state.es.ask()
    fitness = scorer.candidates(generation_seeds(seed, generation, config.trials), solutions, state).mean(axis=1)
    state.es.tell(solutions, (-fitness).tolist())  # cma minimises
    state.generation = generation + 1
    best = int(np.argmax(fitness))
    if fitness[best] > state.best_candidate_return:
        state.best_candidate_return = float(fitness[best])
        LinearController.from_params(solutions[best], *shape, config.squash).save(out / BEST_CANDIDATE_FILE)
    mean_controller = LinearController.from_params(np.asarray(state.es.mean), *shape, config.squash)
    mean_controller.save(out / CMAES.model_files["last"])
    log.generation(state, fitness, float(state.es.sigma), began)
    return mean_controller


def _select(state, scorer, controller: LinearController, seeds: list[int], out: Path, log) -> None:
    """A model-selection check of the distribution mean on the selection tracks; the best kept."""
    scores, lengths = scorer.selector.run(seeds, params=[controller.params])
    scores = scores[0]
    state.env_frames += int(lengths.sum())
    if scores.mean() > state.best_score:
        state.best_score, state.best_generation = float(scores.mean()), state.generation
        controller.save(out / CMAES.model_files["best"])
    log.selection(state, scores)


class _GenerationLog:
    """A run's ``generations.csv``, ``selection.csv`` and TensorBoard scalars."""

    GENERATIONS = ["generation", "best", "mean", "worst", "sigma", "seconds", "env_steps"]
    SELECTION = ["generation", "mean", "std", "min", "max", "best", "env_steps"]

    def __init__(self, out: Path, tb) -> None:
        self.out, self.tb, self.row = out, tb, []

    def generation(self, state: CMAESState, fitness: np.ndarray, sigma: float, began: float) -> None:
        """The generation just told: its returns, sigma and seconds since ``began``."""
        self.row = [state.generation, float(fitness.max()), float(fitness.mean()), float(fitness.min()), sigma]
        seconds = round(time.perf_counter() - began, 3)
        _append_csv(self.out / "generations.csv", self.GENERATIONS, [*self.row, seconds, state.env_steps])
        for tag, value in zip(("best_return", "mean_return", "worst_return", "sigma"), self.row[1:], strict=True):
            self.tb.add_scalar(f"cmaes/{tag}", value, state.generation)

    def selection(self, state: CMAESState, scores: np.ndarray) -> None:
        stats = [float(scores.mean()), float(scores.std()), float(scores.min()), float(scores.max())]
        _append_csv(
            self.out / "selection.csv", self.SELECTION, [state.generation, *stats, state.best_score, state.env_steps]
        )
        self.tb.add_scalar("eval/mean_return", stats[0], state.generation)
        self.tb.add_scalar("eval/best_return", state.best_score, state.generation)

    def close(self) -> None:
        self.tb.close()


def _finish(folder: RunFolder, state: CMAESState) -> None:
    """Record the finished run's progress and frame counts in agent.json."""
    dreamt = {"dream_steps": state.dream_steps} if state.settings["dream"] is not None else {}
    folder.finish(progress=state.progress(), env_frames=state.env_frames, **dreamt)
