"""
Training the SB3 algorithms (``sb3-wm train ppo|ddpg``) on [z, h] or pixels: the training VecEnv, the model with
the paper's networks, and the callbacks (per-episode CSV, model selection on fixed seeds, checkpoints to resume).
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import warnings
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from stable_baselines3.common.callbacks import BaseCallback

from sb3_worldmodel.agents.algorithms import SB3_ALGORITHMS
from sb3_worldmodel.agents.configs import SB3AgentConfig
from sb3_worldmodel.agents.episodes import AgentSpec, make_runner
from sb3_worldmodel.agents.folder import (
    AGENT_FILE,
    CANDIDATES_DIR,
    OBS_WORLD_MODEL,
    Agent,
    RunFolder,
    candidate_files,
    read_agent_info,
    resolve_world_model,
    train_env_seed,
)
from sb3_worldmodel.agents.normalization import OBS_STATS_FILES, ObservationStats
from sb3_worldmodel.agents.pixels import wrap_pixels
from sb3_worldmodel.agents.registry import ALGORITHMS, Algorithm
from sb3_worldmodel.dream import DreamConfig, WorldModelDreamVecEnv
from sb3_worldmodel.envs.actions import map_vec_actions
from sb3_worldmodel.envs.factory import make_raw_env
from sb3_worldmodel.envs.repeat import repeat_actions
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import atomic_write, write_json
from sb3_worldmodel.models.device import resolve_device
from sb3_worldmodel.parallel.backend import worker_context
from sb3_worldmodel.parallel.lifetime import die_with_parent_if_worker
from sb3_worldmodel.wrappers import VecWorldModel, WorldModelObsWrapper, load_world_model

REPLAY_BUFFER_FILE = "replay_buffer.pkl"
VEC_NORMALIZE_FILE = "vec_normalize.pkl"
"""The VecNormalize of ``normalize_reward`` / ``normalize_obs``, pickled, for resuming; acting reads the observation
statistics from their ``.npz`` (:data:`~sb3_worldmodel.agents.normalization.OBS_STATS_FILES`)."""


def _raw_env(**kwargs: Any):
    """:func:`make_raw_env` that, in a SubprocVecEnv worker, ends the worker with the training process."""
    die_with_parent_if_worker()
    return make_raw_env(**kwargs)


def make_training_env(
    config: SB3AgentConfig,
    world_model: str | os.PathLike | None,
    seed: int,
    device: torch.device | str = "cpu",
    dream: DreamConfig | None = None,
):
    """
    The SB3 training VecEnv: raw frames (Monitor-wrapped, so infos carry episode returns) -> [z, h] or pixels; with
    ``dream``, ``n_envs`` batched dreams of the world model (VecMonitor-wrapped).
    """
    if config.normalize_obs and world_model is None:
        raise UserError("normalize_obs: only for [z, h] observations (pixel policies scale their images themselves)")
    env = map_vec_actions(_make_observing_env(config, world_model, seed, device, dream), config.action_map)
    if config.normalize_reward or config.normalize_obs:
        from stable_baselines3.common.vec_env import VecNormalize

        env = VecNormalize(env, norm_obs=config.normalize_obs, norm_reward=config.normalize_reward, gamma=config.gamma)
    return env


def _make_observing_env(
    config: SB3AgentConfig,
    world_model: str | os.PathLike | None,
    seed: int,
    device: torch.device | str,
    dream: DreamConfig | None,
):
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    if dream is not None:
        dreams = WorldModelDreamVecEnv(
            world_model,
            config.n_envs,
            dream.temperature,
            dream.starts,
            dream.max_episode_steps,
            dream.done_threshold,
            device=device,
            fast_env=config.fast_env,
        )
        dreams.seed(seed)
        return VecMonitor(dreams)

    vec_env_cls, vec_env_kwargs = DummyVecEnv, None
    if config.vec_env == "subproc" and config.n_envs > 1:  # the workers start from the preloaded forkserver
        vec_env_cls, vec_env_kwargs = SubprocVecEnv, {"start_method": worker_context().get_start_method()}
    env_kwargs = {
        "fast": config.fast_env,
        "max_episode_steps": config.max_episode_steps,
        "no_progress_patience": config.no_progress_patience,
        "no_progress_penalty": config.no_progress_penalty,
        "skipped_tile_penalty": config.skipped_tile_penalty,
        "skipped_tile_charge": config.skipped_tile_charge,
    }
    common = {"seed": seed, "env_kwargs": env_kwargs, "vec_env_cls": vec_env_cls, "vec_env_kwargs": vec_env_kwargs}
    if world_model is not None and config.action_repeat == 1:
        venv = make_vec_env(_raw_env, config.n_envs, **common)
        return VecWorldModel(venv, world_model, device=device)  # one batched encode for all envs
    # Pixels, or a world model that must read every frame inside an action repeat: wrapped in each env.
    wrapper_kwargs = {
        "world_model": None if world_model is None else str(world_model),
        "image_size": config.image_size,
        "frame_stack": config.frame_stack,
        "repeat": config.action_repeat,
    }
    return make_vec_env(_raw_env, config.n_envs, wrapper_class=_observe, wrapper_kwargs=wrapper_kwargs, **common)


def _observe(env: gym.Env, world_model: str | None, image_size: int, frame_stack: int, repeat: int) -> gym.Env:
    """One training env's observations: pixels or [z, h], then the action repeat (as ``Agent.wrap_env``)."""
    env = wrap_pixels(env, image_size, frame_stack) if world_model is None else WorldModelObsWrapper(env, world_model)
    return repeat_actions(env, repeat)


def _load_checkpoint_file(path: Path, load, then: str):
    """``load(path)``, with a damaged file reported in one line that says what deleting it does (``then``)."""
    try:
        return load(path)
    except Exception as exc:  # a damaged zip or pickle raises many kinds
        raise UserError(f"checkpoint '{path}': unreadable ({exc}); delete it to {then}") from None


def _restore_vec_normalize(stats: Path, env):
    from stable_baselines3.common.vec_env import VecNormalize

    restored = VecNormalize.load(str(stats), env.venv)
    restored.training = True
    return restored


def save_checkpoint(model, agent_dir: Path, config: SB3AgentConfig, algo: str) -> None:
    """The checkpoint a rerun resumes from: the model and, where used, replay buffer and reward statistics."""
    # Atomic, so that a run killed while saving resumes from the previous checkpoint, never from half a file.
    atomic_write(agent_dir / ALGORITHMS[algo].model_files["last"], model.save)
    if getattr(config, "save_replay_buffer", False):
        atomic_write(agent_dir / REPLAY_BUFFER_FILE, model.save_replay_buffer)
    normalizer = model.get_vec_normalize_env()
    if normalizer is not None:
        atomic_write(agent_dir / VEC_NORMALIZE_FILE, lambda tmp: normalizer.save(str(tmp)))
        if normalizer.norm_obs:
            ObservationStats.of(normalizer).save(agent_dir / OBS_STATS_FILES["last"])


def build_model(algo: str, config: SB3AgentConfig, env, pixels: bool, seed: int, device, tensorboard_log: str):
    """A new SB3 model of ``algo`` with the paper's networks and hyperparameters (:mod:`.algorithms`)."""
    entry = SB3_ALGORITHMS[algo]
    kwargs = entry.make_kwargs(config, env, pixels)
    policy = kwargs.pop("policy")
    return entry.sb3_class(policy, env, tensorboard_log=tensorboard_log, seed=seed, device=device, **kwargs)


def train_sb3(
    algorithm: Algorithm,
    out_dir: Path,
    world_model: str | os.PathLike | None,
    config: SB3AgentConfig,
    *,
    seed: int,
    device: str | torch.device,
    progress_bar: bool,
    backend: Any = None,
    dream: DreamConfig | None = None,
) -> Path:
    """:meth:`Algorithm.train <sb3_worldmodel.agents.registry.Algorithm.train>` of an SB3 algorithm. ``backend`` is
    not used: the SB3 algorithms step their own vector envs."""
    algo = algorithm.name
    pixels = world_model is None
    if dream is not None and config.action_repeat > 1:
        raise UserError(f"action_repeat {config.action_repeat}: not with dream, whose steps are one frame each")
    torch_device = resolve_device(device)
    folder = RunFolder(out_dir, algo, world_model)
    previous = folder.previous
    dream_settings = None if dream is None else dream.to_dict()
    if previous and previous.get("dream") != dream_settings:
        raise UserError(
            f"out_dir '{out_dir}': the run there has dream settings {previous.get('dream')}, not {dream_settings}; "
            "rerun with the same ones to resume it, or choose another out_dir"
        )
    model_path = out_dir / ALGORITHMS[algo].model_files["last"]
    progress = (previous or {}).get("progress", {})
    done_steps = int(progress.get("timesteps", 0)) if previous and model_path.is_file() else 0
    if done_steps:
        _check_same_settings(out_dir, previous, config, seed)
    if previous and previous.get("status") == "done" and done_steps >= config.timesteps:
        print(f"{out_dir}: already trained for {done_steps} timesteps; nothing to do")
        return out_dir
    info = folder.start(
        config,
        seed,
        progress if previous else {},
        logs={"episodes.csv": "timesteps", "selection.csv": "timesteps"},
        done=done_steps,
        extra_seeds={"train_env": train_env_seed(seed, done_steps)},
        dream=dream_settings,
    )

    env = make_training_env(config, world_model, info["seeds"]["train_env"], torch_device, dream)
    try:
        if done_steps:
            entry = SB3_ALGORITHMS[algo]
            stats = out_dir / VEC_NORMALIZE_FILE
            if config.normalize_obs and not stats.is_file():
                raise UserError(
                    f"checkpoint '{stats}': missing, and the policy was trained on observations scaled by it; "
                    "delete model.zip to start the run afresh"
                )
            if (config.normalize_reward or config.normalize_obs) and stats.is_file():
                then = (
                    "start the run afresh (with model.zip)"
                    if config.normalize_obs
                    else "resume with new reward statistics"
                )
                env = _load_checkpoint_file(stats, partial(_restore_vec_normalize, env=env), then)
            load = partial(entry.sb3_class.load, env=env, device=torch_device)
            model = _load_checkpoint_file(model_path, load, "start the run afresh")
            replay = out_dir / REPLAY_BUFFER_FILE
            if replay.is_file() and hasattr(model, "load_replay_buffer"):
                _load_checkpoint_file(replay, model.load_replay_buffer, "resume with an empty replay buffer")
            if entry.resumed is not None:
                entry.resumed(model, config)
        else:
            model = build_model(algo, config, env, pixels, seed, torch_device, str(out_dir / "tb"))
        callbacks = [
            EpisodeCSVCallback(out_dir / "episodes.csv"),
            ModelSelectionCallback(out_dir, info, config, best_score=progress.get("best_score")),
        ]
        model.learn(
            max(0, config.timesteps - model.num_timesteps),
            callback=callbacks,
            progress_bar=progress_bar,
            reset_num_timesteps=not done_steps,
            tb_log_name=algo.upper(),
        )
    finally:
        env.close()
    save_checkpoint(model, out_dir, config, algo)
    # env steps this agent cost: training plus the model-selection episodes; in a dream, the training steps are
    # dreamt and only the dreams' fresh first frames (this process's) are real
    recorded = read_agent_info(out_dir)["progress"]
    eval_frames = int(recorded.get("eval_frames", 0))
    progress = {"timesteps": int(model.num_timesteps)}
    if dream is None:
        folder.finish(progress, env_frames=int(recorded.get("train_frames", model.num_timesteps)) + eval_frames)
    else:
        real = int(env.get_attr("real_frames")[0])
        folder.finish(progress, env_frames=eval_frames + real, dream_steps=int(model.num_timesteps))
    return out_dir


RESUME_MAY_CHANGE = frozenset({"timesteps", "eval_every"})
"""Settings a rerun may change and still resume its run: train for longer, check more or less often."""


def _check_same_settings(out_dir: Path, previous: dict[str, Any], config: SB3AgentConfig, seed: int) -> None:
    """
    Refuse to resume a run under other settings (besides :data:`RESUME_MAY_CHANGE`): SB3 restores the
    hyperparameters and networks from model.zip, so agent.json would name settings the run never had. A setting
    newer than the run (absent from its agent.json) is not compared.
    """
    then = previous.get("config") or {}
    now = json.loads(json.dumps(config.to_dict()))  # as agent.json holds them: lists, not tuples
    changed = [
        (key, then[key], value)
        for key, value in now.items()
        if key in then and then[key] != value and key not in RESUME_MAY_CHANGE
    ]
    if previous.get("seed", seed) != seed:
        changed.insert(0, ("seed", previous["seed"], seed))
    if changed:
        key, old, new = changed[0]
        raise UserError(
            f"out_dir '{out_dir}': the run there has {key} {old}, not {new}; "
            f"rerun with the same {key} to resume it, or choose another out_dir"
        )


def _csv_appender(path: Path, header: list[str]) -> tuple[Any, Any]:
    new = not path.is_file() or path.stat().st_size == 0
    file = open(path, "a", newline="")  # noqa: SIM115 (kept open for the run)
    writer = csv.writer(file)
    if new:
        writer.writerow(header)
        file.flush()
    return file, writer


class EpisodeCSVCallback(BaseCallback):
    """
    Append every training episode's return to a CSV (the paper's Fig. 5), reading the ``infos[i]["episode"]``
    that SB3's Monitor adds: columns timesteps, env, return, length, seconds (since the run started).

    :param path: CSV file (appended to on resume)
    """

    HEADER = ["timesteps", "env", "return", "length", "seconds"]

    def __init__(self, path: str | os.PathLike, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.path = Path(path)
        self._file = None
        self._writer = None

    def _on_training_start(self) -> None:
        self._file, self._writer = _csv_appender(self.path, self.HEADER)

    def _on_step(self) -> bool:
        rows = [
            [self.num_timesteps, i, info["episode"]["r"], info["episode"]["l"], info["episode"]["t"]]
            for i, info in enumerate(self.locals["infos"])
            if "episode" in info
        ]
        if rows:
            self._writer.writerows(rows)
            self._file.flush()
        return True

    def _on_training_end(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


class ModelSelectionCallback(BaseCallback):
    """
    The paper's model selection: every ``eval_every`` timesteps (and at the end) score the current policy on the
    fixed selection seeds with an :class:`~sb3_worldmodel.agents.episodes.EpisodeRunner`, keep the best as
    ``best_model.zip``. Each check also saves ``model.zip`` (the checkpoint a rerun resumes from) and the
    progress in agent.json.

    With ``final_selection_episodes``, the ``final_selection_top`` best checks keep their models in
    ``candidates/``, and at the end each plays that many more selection episodes: the best mean over all of a
    check's selection episodes wins ``best_model.zip`` (``final_selection.csv``). Ten CarRacing tracks rate a policy
    only roughly, so the best of several close checks is often not the best policy.

    :param agent_dir: the agent folder
    :param info: its agent.json content
    :param config: the run's config (eval_every, eval_episodes, eval_workers, max_episode_steps)
    :param best_score: best selection score of the run so far (resume)
    """

    def __init__(
        self,
        agent_dir: Path,
        info: dict[str, Any],
        config: SB3AgentConfig,
        best_score: float | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        self.agent_dir = agent_dir
        self.info = info
        self.config = config
        self.seeds = list(info["seeds"]["selection"])
        self.best_score = -math.inf if best_score is None else float(best_score)
        progress = info.get("progress", {})
        self.eval_frames = int(progress.get("eval_frames", 0))
        # env frames of training: decisions x the action repeat, less the repeats cut short by an episode's end
        self.train_frames = int(progress.get("train_frames", progress.get("timesteps", 0)))
        self._next_eval = 0
        self._last_eval = -1
        self._agent: Agent | None = None
        self._file = None
        self._writer = None

    def _on_training_start(self) -> None:
        self._next_eval = (self.num_timesteps // self.config.eval_every + 1) * self.config.eval_every
        self._last_eval = self.num_timesteps
        self._checks = _selection_means(self.agent_dir / "selection.csv")
        self._file, self._writer = _csv_appender(
            self.agent_dir / "selection.csv", ["timesteps", "mean", "std", "min", "max", "best"]
        )
        if self.config.eval_workers == 0:
            world_model = None
            if self.info["obs"] == OBS_WORLD_MODEL:
                world_model = load_world_model(resolve_world_model(self.info, self.agent_dir, False), "cpu")
            normalizer = self.model.get_vec_normalize_env() if self.config.normalize_obs else None
            normalize = None if normalizer is None else normalizer.normalize_obs  # the statistics as they are now
            self._agent = Agent(self.info, self.model, world_model, self.agent_dir, "current", normalize)

    def _on_step(self) -> bool:
        self.train_frames += sum(info.get("frames", 1) for info in self.locals["infos"])
        if self.num_timesteps >= self._next_eval:
            self._select()
            while self._next_eval <= self.num_timesteps:
                self._next_eval += self.config.eval_every
        return True

    def _on_training_end(self) -> None:
        if (
            self.num_timesteps != self._last_eval
            or not (self.agent_dir / ALGORITHMS[self.info["algo"]].model_files["best"]).is_file()
        ):
            self._select()
        if self._file is not None:
            self._file.close()
            self._file = None
        if self.config.final_selection_episodes:
            self._final_selection()

    def _select(self) -> None:
        files = ALGORITHMS[self.info["algo"]].model_files
        last = self.agent_dir / files["last"]
        save_checkpoint(self.model, self.agent_dir, self.config, self.info["algo"])
        steps = self.config.max_episode_steps
        if self._agent is not None:
            source: Agent | AgentSpec = self._agent
        else:
            source = AgentSpec(str(self.agent_dir), "last", max_episode_steps=steps)
        with make_runner(source, self.config.eval_workers, steps) as runner:
            returns, lengths = runner.run(self.seeds, self.config.deterministic)
        self.eval_frames += int(lengths.sum())
        mean = float(returns.mean())
        improved = mean > self.best_score
        if improved:
            self.best_score = mean
            best = self.agent_dir / files["best"]
            atomic_write(best, lambda tmp: shutil.copyfile(last, tmp))
            if self.config.normalize_obs:  # the winner acts with the statistics it was checked with
                stats = self.agent_dir / OBS_STATS_FILES["last"]
                atomic_write(self.agent_dir / OBS_STATS_FILES["best"], lambda tmp: shutil.copyfile(stats, tmp))
        self._last_eval = self.num_timesteps
        self._checks[int(self.num_timesteps)] = mean
        if self.config.final_selection_episodes:
            self._keep_candidates(last)
        row = [self.num_timesteps, mean, float(returns.std()), float(returns.min()), float(returns.max())]
        self._writer.writerow([*row, self.best_score])
        self._file.flush()
        self.logger.record("eval/mean_return", mean)
        self.logger.record("eval/best_return", self.best_score)
        progress = {
            "timesteps": int(self.num_timesteps),
            "best_score": self.best_score,
            "eval_frames": self.eval_frames,
            "train_frames": self.train_frames,
        }
        if improved:
            progress["best_timesteps"] = int(self.num_timesteps)
        info = read_agent_info(self.agent_dir)
        info.setdefault("progress", {}).update(progress)
        write_json(self.agent_dir / AGENT_FILE, info)
        self.info["progress"] = info["progress"]

    def _keep_candidates(self, last: Path) -> None:
        """This check's model into ``candidates/`` if it is among the best checks; the ones that no longer are, out."""
        top = _best_checks(self._checks, self.config.final_selection_top)
        (self.agent_dir / CANDIDATES_DIR).mkdir(exist_ok=True)
        model_name, stats_name = candidate_files(int(self.num_timesteps))
        if self.num_timesteps in top:
            atomic_write(self.agent_dir / model_name, lambda tmp: shutil.copyfile(last, tmp))
            if self.config.normalize_obs:
                stats = self.agent_dir / OBS_STATS_FILES["last"]
                atomic_write(self.agent_dir / stats_name, lambda tmp: shutil.copyfile(stats, tmp))
        keep = {name for timesteps in top for name in candidate_files(timesteps)}
        for path in (self.agent_dir / CANDIDATES_DIR).iterdir():
            if f"{CANDIDATES_DIR}/{path.name}" not in keep:
                path.unlink()

    def _final_selection(self) -> None:
        """The best checks replayed on the final-selection seeds; the best over all its episodes -> best_model."""
        config, seeds = self.config, self.info["seeds"]["final_selection"]
        rows = []
        for timesteps in _best_checks(self._checks, config.final_selection_top):
            if not (self.agent_dir / candidate_files(timesteps)[0]).is_file():
                warnings.warn(
                    f"agent folder '{self.agent_dir}': the check at {timesteps} timesteps kept no model in "
                    f"{CANDIDATES_DIR}/ (it ran without final_selection_episodes); left out of the final selection",
                    stacklevel=2,
                )
                continue
            spec = AgentSpec(str(self.agent_dir), candidate=timesteps, max_episode_steps=config.max_episode_steps)
            with make_runner(spec, config.eval_workers) as runner:
                returns, lengths = runner.run(seeds, config.deterministic)
            self.eval_frames += int(lengths.sum())
            check = self._checks[timesteps]
            mean = (check * config.eval_episodes + float(returns.sum())) / (config.eval_episodes + len(seeds))
            rows.append([timesteps, check, float(returns.mean()), mean])
        if not rows:
            return
        winner = max(rows, key=lambda row: row[3])  # the first of equals: the better check
        model_name, stats_name = candidate_files(winner[0])
        files = ALGORITHMS[self.info["algo"]].model_files
        atomic_write(self.agent_dir / files["best"], lambda tmp: shutil.copyfile(self.agent_dir / model_name, tmp))
        if config.normalize_obs:
            stats = self.agent_dir / stats_name
            atomic_write(self.agent_dir / OBS_STATS_FILES["best"], lambda tmp: shutil.copyfile(stats, tmp))

        def write_rows(tmp: Path) -> None:
            with open(tmp, "w", newline="") as file:
                writer = csv.writer(file)
                writer.writerow(["timesteps", "check_mean", "final_mean", "mean", "chosen"])
                writer.writerows([*row, int(row is winner)] for row in rows)

        atomic_write(self.agent_dir / "final_selection.csv", write_rows)
        self.logger.record("eval/final_selection_mean", winner[3])
        self.logger.dump(self.num_timesteps)  # training has ended: nothing else writes the logs out
        info = read_agent_info(self.agent_dir)
        info["progress"].update(
            eval_frames=self.eval_frames,
            best_timesteps=winner[0],
            final_selection={"timesteps": winner[0], "mean": winner[3], "episodes": config.eval_episodes + len(seeds)},
        )
        write_json(self.agent_dir / AGENT_FILE, info)
        self.info["progress"] = info["progress"]


def _selection_means(path: Path) -> dict[int, float]:
    """The selection mean of each check a run made so far, by its timesteps (``selection.csv``)."""
    if not path.is_file():
        return {}
    with open(path, newline="") as file:
        return {int(row["timesteps"]): float(row["mean"]) for row in csv.DictReader(file)}


def _best_checks(checks: dict[int, float], top: int) -> list[int]:
    """The timesteps of the ``top`` best checks by their selection mean, best first (the earlier of equals)."""
    return sorted(checks, key=lambda timesteps: (-checks[timesteps], timesteps))[:top]
