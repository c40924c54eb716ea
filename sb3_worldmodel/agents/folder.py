"""
The agent folder that ``sb3-wm train`` writes, and :func:`load_agent`, which rebuilds the agent from it::

    agent.json          algorithm, observation mode, world model (path, sha256), config, seeds, versions, env id
    model.zip           last SB3 model                     | controller.npz  last CMA-ES distribution mean
    best_model.zip      model-selection winner (SB3)       | best_model.npz  model-selection winner (CMA-ES)
    episodes.csv        every training episode's return (SB3)
    generations.csv     best, mean, worst return and sigma per generation (CMA-ES)
    selection.csv       model-selection evaluations (fixed seeds)
    final_selection.csv with final_selection_episodes: the best checks replayed on more selection seeds (SB3)
    candidates/         with final_selection_episodes: the best checks' models, model_<timesteps>.zip (and their
                        obs_stats_<timesteps>.npz), kept for the final selection and after it (SB3)
    best_candidate.npz  best single candidate of any generation, on its generation's tracks (CMA-ES)
    es_state.pkl        pickled CMA-ES state, for resuming (CMA-ES)
    replay_buffer.pkl   with save_replay_buffer: the replay buffer of the last checkpoint (off-policy)
    vec_normalize.pkl   with normalize_reward / normalize_obs: the pickled VecNormalize, for resuming (SB3)
    obs_stats.npz       with normalize_obs: the observation scaling of model.zip; best_obs_stats.npz, of
                        best_model.zip (SB3)
    tb/                 TensorBoard logs
    eval.json           written by ``sb3-wm evaluate``
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_worldmodel._version import __version__
from sb3_worldmodel.agents.configs import AgentConfig
from sb3_worldmodel.agents.normalization import OBS_STATS_FILES, ObservationStats
from sb3_worldmodel.agents.registry import (
    ALGORITHMS,
    acting_objects,
    load_config,
    saved_model_data,
)
from sb3_worldmodel.envs.actions import map_actions
from sb3_worldmodel.envs.factory import env_id, make_raw_env
from sb3_worldmodel.envs.repeat import repeat_actions
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import atomic_write, file_sha256, not_a_dir, resolve_path, write_json
from sb3_worldmodel.seeds import SELECTION, TEST, TRAINING, VALIDATION

# torch, SB3 and the world-model wrappers are imported where an agent is made or loaded, so that reading agent
# folders and their seeds (sb3-wm curves, every command's --help) imports neither.

OBS_WORLD_MODEL = "world_model"
OBS_PIXELS = "pixels"
AGENT_FILE = "agent.json"
AGENT_FORMAT = "sb3-worldmodel-agent"
AGENT_FORMAT_VERSION = 1
CANDIDATES_DIR = "candidates"

# Episode seed ranges: sb3_worldmodel.seeds (selection checks take the first eval_episodes seeds of SELECTION at
# every check, then the next final_selection_episodes for the final selection).
SELECTION_SEED = SELECTION.start  # 900_000
EVAL_SEED = VALIDATION.start  # 1_000_000: `sb3-wm evaluate`'s default, the validation split
TEST_SEED = TEST.start  # 1_500_000
TRAIN_SEED_BASE = TRAINING.start  # 2_000_000
SEED_LIMIT = TRAINING.stop  # 2**31


class WorldModelChangedWarning(UserWarning):
    """The world-model file differs from the one the agent was trained with."""


def read_agent_info(agent_dir: str | os.PathLike) -> dict[str, Any]:
    """
    The ``agent.json`` of an agent folder.

    :raises UserError: no such folder, no or unreadable agent.json, an unknown format
    """
    agent_dir = resolve_path(agent_dir)
    label = f"agent folder '{agent_dir}'"
    if reason := not_a_dir(agent_dir):
        raise UserError(f"{label}: {reason}")
    path = agent_dir / AGENT_FILE
    if not path.is_file():
        raise UserError(f"{label}: no {AGENT_FILE} (not an agent folder written by `sb3-wm train`)")
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{label}: {AGENT_FILE} is unreadable ({exc})") from None
    if not isinstance(info, dict) or info.get("format") != AGENT_FORMAT:
        raise UserError(f"{label}: {AGENT_FILE} is not an sb3-worldmodel agent description")
    if info.get("format_version", 0) > AGENT_FORMAT_VERSION:
        raise UserError(f"{label}: {AGENT_FILE} is of a newer format than this sb3-worldmodel reads; upgrade it")
    if info.get("algo") not in ALGORITHMS or info.get("obs") not in (OBS_WORLD_MODEL, OBS_PIXELS):
        raise UserError(f"{label}: {AGENT_FILE} names an unknown algorithm or observation mode")
    return info


def new_agent_info(
    algo: str,
    agent_dir: Path,
    config: AgentConfig,
    seed: int,
    world_model: str | os.PathLike | None,
    extra_seeds: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``agent.json`` content of a new training run."""
    import stable_baselines3
    import torch

    info: dict[str, Any] = {
        "format": AGENT_FORMAT,
        "format_version": AGENT_FORMAT_VERSION,
        "algo": algo,
        "obs": OBS_PIXELS if world_model is None else OBS_WORLD_MODEL,
        "world_model": None,
        "pixels": None,
        "env_id": env_id(config.fast_env),
        "fast_env": config.fast_env,
        "action_repeat": getattr(config, "action_repeat", 1),
        "action_map": getattr(config, "action_map", "env"),
        "config": config.to_dict(),
        "seed": seed,
        "seeds": {
            "selection": list(range(SELECTION_SEED, SELECTION_SEED + config.eval_episodes)),
            **final_selection_seeds(config),
            **(extra_seeds or {}),
        },
        "files": dict(ALGORITHMS[algo].model_files),
        "status": "running",
        "progress": {},
        "versions": {
            "sb3_worldmodel": __version__,
            "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__,
            "gymnasium": gym.__version__,
            "python": sys.version.split()[0],
        },
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    if world_model is not None:
        wm_path = Path(world_model).resolve()
        info["world_model"] = {
            "path": str(wm_path),
            "relpath": os.path.relpath(wm_path, agent_dir.resolve()),
            "sha256": file_sha256(wm_path),
        }
    else:
        info["pixels"] = {
            "image_size": getattr(config, "image_size", 64),
            "frame_stack": getattr(config, "frame_stack", 2),
            "interpolation": "area",
        }
    return info


def final_selection_seeds(config: AgentConfig) -> dict[str, list[int]]:
    """``{"final_selection": seeds}``, the selection seeds after the checks', where the config has a final selection."""
    episodes = getattr(config, "final_selection_episodes", 0)
    first = SELECTION_SEED + config.eval_episodes
    return {"final_selection": list(range(first, first + episodes))} if episodes else {}


def candidate_files(timesteps: int) -> tuple[str, str]:
    """The model file and observation statistics (``normalize_obs``) of the final-selection candidate checked at
    ``timesteps``, relative to the agent folder."""
    return f"{CANDIDATES_DIR}/model_{timesteps}.zip", f"{CANDIDATES_DIR}/obs_stats_{timesteps}.npz"


def resolve_world_model(info: dict[str, Any], agent_dir: Path, check_hash: bool = True) -> Path:
    """
    The world-model file an agent was trained with: its path relative to the agent folder if that exists
    (the run folder was moved), else the recorded absolute path.

    :param check_hash: warn (:class:`WorldModelChangedWarning`) when the file no longer matches the record
    :raises UserError: the file is gone
    """
    record = info["world_model"]
    candidates = [agent_dir / record["relpath"]] if record.get("relpath") else []
    with contextlib.suppress(UserError):
        candidates.append(resolve_path(record["path"]))  # a path, or a shipped model's pretrained:NAME
    path = next((p.resolve() for p in candidates if p.is_file()), None)
    if path is None:
        raise UserError(f"agent folder '{agent_dir}': its world model '{record['path']}' is missing")
    if check_hash and record.get("sha256"):
        sha = file_sha256(path)
        if sha != record["sha256"]:
            warnings.warn(
                f"world model '{path}' changed since agent '{agent_dir}' was trained "
                f"(sha256 {sha[:12]}... != recorded {record['sha256'][:12]}...); results may differ",
                WorldModelChangedWarning,
                stacklevel=2,
            )
    return path


class Agent:
    """
    A trained agent: its policy and the observation wrappers it was trained with.

    :param info: the ``agent.json`` content
    :param policy: an SB3 model or a :class:`~sb3_worldmodel.agents.controller.LinearController`
    :param world_model: the loaded world model (world-model agents)
    :param agent_dir: the folder it was loaded from (None: built in memory)
    :param which: "best" or "last", the model file it was loaded from
    """

    def __init__(
        self,
        info: dict[str, Any],
        policy: Any,
        world_model: Any = None,
        agent_dir: Path | None = None,
        which: str | None = None,
        normalize: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        self.info = info
        self.policy = policy
        self.world_model = world_model
        self.agent_dir = agent_dir
        self.which = which
        self.normalize = normalize

    @property
    def algo(self) -> str:
        return self.info["algo"]

    @property
    def deterministic(self) -> bool:
        """Whether the agent acts with its mean action: its config's ``deterministic`` (True where it has none)."""
        return bool(self.info.get("config", {}).get("deterministic", True))

    def acts_deterministically(self, deterministic: bool | None = None) -> bool:
        """``deterministic`` where given (a command-line override), else the agent's own :attr:`deterministic`."""
        return self.deterministic if deterministic is None else deterministic

    @property
    def obs_mode(self) -> str:
        """ "world_model" or "pixels"."""
        return self.info["obs"]

    def make_env(self, render_mode: str | None = None, max_episode_steps: int | None = None) -> gym.Env:
        """A fresh wrapped env of the kind the agent was trained on."""
        raw = make_raw_env(self.info.get("fast_env", True), render_mode, max_episode_steps)
        return self.wrap_env(raw)

    def wrap_env(self, env: gym.Env) -> gym.Env:
        """Apply the observation wrappers, action repeat and action map the agent was trained with to a raw env."""
        if self.obs_mode == OBS_WORLD_MODEL:
            from sb3_worldmodel.wrappers import WorldModelObsWrapper

            env = WorldModelObsWrapper(env, self.world_model)
        else:
            from sb3_worldmodel.agents.pixels import wrap_pixels

            pixels = self.info["pixels"]
            env = wrap_pixels(env, pixels["image_size"], pixels["frame_stack"], pixels["interpolation"])
        env = repeat_actions(env, self.info.get("action_repeat", 1))  # older agent folders record neither
        return map_actions(env, self.info.get("action_map", "env"))

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Action(s) for one observation or a batch, like SB3's ``model.predict``: returns (action, state)."""
        if self.normalize is not None:
            observation = self.normalize(observation)
        return self.policy.predict(observation, state=state, episode_start=episode_start, deterministic=deterministic)

    def __repr__(self) -> str:
        where = f" from '{self.agent_dir}' ({self.which})" if self.agent_dir else ""
        return f"Agent({self.algo}, {self.obs_mode}{where})"


def load_agent(
    agent_dir: str | os.PathLike,
    which: str = "best",
    device: str = "cpu",
    check_hash: bool = True,
    candidate: int | None = None,
) -> Agent:
    """
    Rebuild a trained agent from its folder.

    :param agent_dir: a folder written by ``sb3-wm train``
    :param which: "best" (the model-selection winner) or "last" (the end of training)
    :param device: torch device of the policy and world model
    :param check_hash: warn when the world model no longer matches the agent's record
    :param candidate: instead of ``which``, the final-selection candidate checked at this many timesteps (SB3)
    :raises UserError: missing folder, agent.json, model file or world model
    """
    from sb3_worldmodel.wrappers import load_world_model

    if which not in ("best", "last"):
        raise UserError(f"which: expected 'best' or 'last', got {which!r}")
    agent_dir = resolve_path(agent_dir)
    info = read_agent_info(agent_dir)
    record = ALGORITHMS[info["algo"]]
    model_path = agent_dir / record.model_files[which]
    stats_path = agent_dir / OBS_STATS_FILES[which]
    if candidate is not None:
        which = "candidate"
        model_path, stats_path = (agent_dir / name for name in candidate_files(candidate))
    if not model_path.is_file():
        hint = {
            "best": " (no model selection ran yet; use which='last')",
            "last": " (training never saved)",
            "candidate": " (that check is not among the best kept for the final selection)",
        }[which]
        raise UserError(f"agent folder '{agent_dir}': {model_path.name} is missing{hint}")
    world_model = None
    if info["obs"] == OBS_WORLD_MODEL:
        wm_path = resolve_world_model(info, agent_dir, check_hash)
        world_model = load_world_model(wm_path, device)
        if record.sb3 is not None:
            _check_observation_size(agent_dir, model_path, _saved_observation_size(model_path), wm_path, world_model)
    custom_objects, normalize = None, None
    if record.sb3 is not None:
        # Acting needs no pickled object of the model file: the spaces come from the env the agent runs on.
        env = Agent(info, None, world_model).make_env()
        config = load_config(info["algo"], info["config"], f"agent folder '{agent_dir}': agent.json config")
        pixels = info["obs"] == OBS_PIXELS
        custom_objects = acting_objects(info["algo"], config, env.observation_space, env.action_space, pixels)
        env.close()
        if getattr(config, "normalize_obs", False):
            stats = ObservationStats.load(stats_path, env.observation_space.shape)
            normalize = stats.normalize
    policy = record.load(model_path, device, custom_objects)
    if world_model is not None and record.sb3 is None:
        _check_observation_size(agent_dir, model_path, getattr(policy, "obs_size", None), wm_path, world_model)
    return Agent(info, policy, world_model, agent_dir, which, normalize)


def _saved_observation_size(model_path: Path) -> int | None:
    """The observation size an SB3 model file was trained on, from the readable part of its ``data`` JSON."""
    try:
        return int(np.prod(saved_model_data(model_path)["observation_space"]["shape"]))
    except (KeyError, TypeError, ValueError):
        return None  # loading the model reports what is wrong with the file


def _check_observation_size(
    agent_dir: Path, model_path: Path, expected: int | None, wm_path: Path, world_model: Any
) -> None:
    """
    :raises UserError: the policy reads observations of another size than its world model gives (the world-model
        file was replaced by one of other sizes since training)
    """
    wm_obs = world_model.config.obs_size
    if expected is not None and expected != wm_obs:
        raise UserError(
            f"agent folder '{agent_dir}': {model_path.name} reads observations of size {expected}, its world model "
            f"'{wm_path}' gives {wm_obs} (the world model changed size since training); restore it or retrain"
        )


def check_resume(out_dir: Path, algo: str, world_model: str | os.PathLike | None) -> dict[str, Any] | None:
    """
    The agent.json of a run to resume in ``out_dir``, or None for a new run.

    :raises UserError: the folder holds another kind of agent
    """
    if not (out_dir / AGENT_FILE).is_file():
        if out_dir.is_dir() and any(out_dir.iterdir()):
            raise UserError(
                f"out_dir '{out_dir}': folder is not empty and holds no {AGENT_FILE}; choose another out_dir"
            )
        return None
    info = read_agent_info(out_dir)
    if info.get("status") != "done" and not _saved_anything(out_dir, info["algo"]):
        return None  # a run that failed or was killed before its first checkpoint: start afresh, whatever it was
    obs = OBS_PIXELS if world_model is None else OBS_WORLD_MODEL
    if info["algo"] != algo or info["obs"] != obs:
        raise UserError(
            f"out_dir '{out_dir}': holds a {info['algo']} agent on {info['obs']}, not {algo} on {obs}; "
            "choose another out_dir"
        )
    if world_model is not None and info["world_model"]["sha256"] != file_sha256(world_model):
        raise UserError(
            f"out_dir '{out_dir}': was trained with another world model ({info['world_model']['path']}); "
            "choose another out_dir"
        )
    return info


RESUME_FILES = ("es_state.pkl",)
"""Files besides the model files that a run resumes from (CMA-ES's state)."""


def _saved_anything(out_dir: Path, algo: str) -> bool:
    names = [*ALGORITHMS[algo].model_files.values(), *RESUME_FILES]
    return any((out_dir / name).is_file() for name in names)


class RunFolder:
    """
    The agent folder of one training run, for CMA-ES and the SB3 algorithms alike: whether it resumes a run, its
    agent.json from start to finish, and its CSV logs cut back to the point a resumed run continues from.

    :param path: the agent folder
    :param algo: the run's algorithm
    :param world_model: its world-model checkpoint (None: pixels)
    :raises UserError: the folder holds something else (:func:`check_resume`)
    """

    def __init__(self, path: str | os.PathLike, algo: str, world_model: str | os.PathLike | None) -> None:
        self.path, self.algo, self.world_model = Path(path), algo, world_model
        self.previous = check_resume(self.path, algo, world_model)
        """The agent.json of the run this one resumes, or None for a new run."""

    def start(
        self,
        config: AgentConfig,
        seed: int,
        progress: dict[str, Any],
        logs: dict[str, str],
        done: int,
        extra_seeds: dict[str, Any] | None = None,
        **fields: Any,
    ) -> dict[str, Any]:
        """
        Write the run's agent.json ("running"; a resumed run keeps its creation time) and cut each CSV of ``logs``
        (file name -> its step column) back to the rows up to ``done``; return the agent.json content.

        :param fields: further agent.json entries
        """
        info = new_agent_info(self.algo, self.path, config, seed, self.world_model, extra_seeds=extra_seeds)
        if self.previous is not None:
            info["created"] = self.previous.get("created", info["created"])
        info["progress"] = progress
        info.update(fields)
        self.path.mkdir(parents=True, exist_ok=True)
        write_json(self.path / AGENT_FILE, info)
        for name, column in logs.items():
            truncate_csv(self.path / name, column, done)
        return info

    def finish(self, progress: dict[str, Any], **fields: Any) -> dict[str, Any]:
        """
        Mark the run done in agent.json: ``progress`` over what the run recorded there, ``fields`` set
        (env_frames, ...); return its content.
        """
        info = read_agent_info(self.path)
        info["progress"] = {**info.get("progress", {}), **progress}
        info.update(fields, status="done")
        write_json(self.path / AGENT_FILE, info)
        return info


def mark_failed(out_dir: Path, error: BaseException, written_since: int | None) -> None:
    """
    Record in agent.json that this run stopped (``status`` "failed" or "interrupted", ``error`` its one line),
    when this run wrote it (modified after ``written_since``, ns) and it still says "running".
    """
    path = out_dir / AGENT_FILE
    try:
        if not path.is_file() or path.stat().st_mtime_ns == written_since:
            return
        info = json.loads(path.read_text())
        if not isinstance(info, dict) or info.get("status") != "running":
            return
        interrupted = isinstance(error, KeyboardInterrupt)
        info["status"] = "interrupted" if interrupted else "failed"
        info["error"] = (str(error).splitlines() or [type(error).__name__])[0][:500]
        text = json.dumps(info, indent=2) + "\n"
        atomic_write(path, lambda tmp: Path(tmp).write_text(text))
    except (OSError, ValueError):
        pass  # the original error matters more than this record


def agent_file_mtime(out_dir: Path) -> int | None:
    """agent.json's modification time (ns), None when there is none: see :func:`mark_failed`."""
    path = Path(out_dir) / AGENT_FILE
    return path.stat().st_mtime_ns if path.is_file() else None


def train_env_seed(seed: int, num_timesteps: int = 0) -> int:
    """First env seed of a (resumed) SB3 run: in the training range, distinct per run seed and resume point."""
    return TRAIN_SEED_BASE + (1_000_003 * seed + num_timesteps) % (SEED_LIMIT - TRAIN_SEED_BASE - 10_000)


def truncate_csv(path: Path, column: str, last: int) -> None:
    """
    Drop the rows whose ``column`` is past ``last``: rows logged after the checkpoint a run resumes from
    (written just before an interruption), so the resumed run appends cleanly.
    """
    if not path.is_file():
        return
    with open(path, newline="") as file:
        rows = list(csv.reader(file))
    if not rows or column not in rows[0]:
        return
    index = rows[0].index(column)
    kept = [rows[0]] + [row for row in rows[1:] if row and float(row[index]) <= last]
    if len(kept) != len(rows):

        def write(tmp: str) -> None:
            with open(tmp, "w", newline="") as file:
                csv.writer(file).writerows(kept)

        atomic_write(path, write)
