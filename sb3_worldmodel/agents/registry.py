"""
The algorithms ``sb3-wm train`` knows, by name, one :class:`Algorithm` record each: its settings, model files,
training curve, what it trains on, how it trains and how a model file loads. CMA-ES is ours (:mod:`.controller`,
:mod:`.cmaes`); the SB3 algorithms come from :mod:`.algorithms`. Adding an algorithm is one record here (and, for
an SB3 one, its entry there); no caller asks for an algorithm by name.
"""

from __future__ import annotations

import importlib
import importlib.resources
import io
import json
import os
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from sb3_worldmodel.agents.algorithms import SB3_ALGORITHMS, SB3Algorithm
from sb3_worldmodel.agents.configs import AgentConfig, CMAESConfig
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import TRAIN_PACKAGE, atomic_write, read_yaml, shipped_names
from sb3_worldmodel.settings import load_settings


@dataclass(frozen=True)
class Algorithm:
    """One algorithm of ``sb3-wm train``: everything the package asks of it."""

    name: str
    """Command-line name: ``sb3-wm train NAME``."""
    title: str
    """Name in tables and figures."""
    config_class: type[AgentConfig]
    """Its settings, the paper's as defaults."""
    model_files: dict[str, str]
    """The model files of its agent folder: "last" (the end of training) and "best" (the model-selection winner)."""
    trainer: str
    """Where its training function is, ``module:name`` (imported at first use): called as
    ``(algorithm, out_dir, world_model, config, seed=, device=, progress_bar=, backend=, dream=)``."""
    training_log: str
    """The CSV of its training curve in the agent folder: one row per generation or per training episode."""
    flag_fields: tuple[str, ...]
    """Config fields with an ``sb3-wm train`` flag of their own (the fields every algorithm has: see
    :data:`COMMON_FLAG_FIELDS`)."""
    on_pixels: bool = False
    """Whether it also trains on pixels (Table I's baseline column; otherwise that column is the untrained agent)."""
    candidate_backend: bool = False
    """Whether it scores candidates on worker processes or Ray actors (``--workers``, ``--backend``)."""
    sb3: SB3Algorithm | None = None
    """Its SB3 entry (the class, how the model is built), for an SB3 algorithm."""

    @property
    def baseline_column(self) -> str:
        """What Table I's baseline column holds for it: an agent on "pixels", or the "untrained" one."""
        return "pixels" if self.on_pixels else "untrained"

    def train(
        self,
        out_dir: Path,
        world_model: str | os.PathLike | None,
        config: AgentConfig,
        *,
        seed: int,
        device: Any,
        progress_bar: bool,
        backend: Any,
        dream: Any,
    ) -> Path:
        """Train into ``out_dir`` with a checked config (:func:`sb3_worldmodel.agents.train.train_agent`)."""
        module, name = self.trainer.split(":")
        trainer = getattr(importlib.import_module(module), name)
        return trainer(
            self,
            out_dir,
            world_model,
            config,
            seed=seed,
            device=device,
            progress_bar=progress_bar,
            backend=backend,
            dream=dream,
        )

    def load(self, path: Path, device: str = "cpu", custom_objects: dict | None = None) -> Any:
        """
        The model in one model file: an SB3 model, or the linear controller.

        :param custom_objects: SB3's: entries of the file to replace rather than unpickle (:func:`acting_objects`)
        """
        if self.sb3 is None:
            from sb3_worldmodel.agents.controller import LinearController

            return LinearController.load(path)
        if custom_objects is not None:
            # whatever else the file pickled, acting does not read: None rather than unpickled
            pickled = [
                key
                for key, value in saved_model_data(path).items()
                if isinstance(value, dict) and ":serialized:" in value
            ]
            custom_objects = {**dict.fromkeys(pickled), **custom_objects}
        try:
            return self.sb3.sb3_class.load(path, device=device, custom_objects=custom_objects)
        except Exception as exc:  # SB3 raises many kinds on a damaged zip
            raise UserError(f"model '{path}': not a loadable SB3 {self.name.upper()} model ({exc})") from None


COMMON_FLAG_FIELDS = ("eval_every", "eval_episodes")
"""Config fields every algorithm has that ``sb3-wm train`` gives a flag."""

CMAES = Algorithm(
    name="cmaes",
    title="CMA-ES",
    config_class=CMAESConfig,
    model_files={"last": "controller.npz", "best": "best_model.npz"},
    trainer="sb3_worldmodel.agents.cmaes:train_cmaes_algorithm",
    training_log="generations.csv",
    flag_fields=("generations", "popsize", "trials", "batch_episodes", "workers"),
    candidate_backend=True,
)
"""CMA-ES on the linear controller, on [z, h] only."""


def _sb3_record(entry: SB3Algorithm) -> Algorithm:
    return Algorithm(
        name=entry.name,
        title=entry.title,
        config_class=entry.config_class,
        model_files={"last": "model.zip", "best": "best_model.zip"},
        trainer="sb3_worldmodel.agents.sb3:train_sb3",
        training_log="episodes.csv",
        flag_fields=("timesteps", "n_envs"),
        on_pixels=True,
        sb3=entry,
    )


ALGORITHMS: dict[str, Algorithm] = {
    "cmaes": CMAES,
    **{name: _sb3_record(SB3_ALGORITHMS[name]) for name in sorted(SB3_ALGORITHMS)},
}
"""Every algorithm by name: CMA-ES, then the SB3 ones alphabetically (the paper's order: CMA-ES, DDPG, PPO)."""
ALGOS: tuple[str, ...] = tuple(ALGORITHMS)
"""Every algorithm name, in :data:`ALGORITHMS`' order."""


def algorithm(name: str) -> Algorithm:
    """:raises UserError: ``name`` is not a known algorithm"""
    check_algo(name)
    return ALGORITHMS[name]


def check_algo(algo: str) -> None:
    """:raises UserError: ``algo`` is not a known algorithm"""
    if algo not in ALGORITHMS:
        raise UserError(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGOS)}")


RENAMED_CONFIGS: dict[str, str] = {
    "cmaes_pop24": "cmaes_best",
    "ppo_tuned": "ppo_best",
    "ddpg_tuned": "ddpg_best",
    "sac_tiles": "sac_best",
    "tqc_tuned": "tqc_best",
    "crossq_nstep3": "crossq_best",
    **{name: f"ablations/{name}" for name in ("cmaes_tuned", "cmaes_tiles")},
    **{name: f"ablations/{name}" for name in ("sac_tuned", "sac_repeat2", "sac_nstep3", "sac_sampled")},
}
"""Shipped config names of release 0.1 and their names now: each old name loads the same settings, with a
FutureWarning, until the next release."""
REMOVED_CONFIGS = ("sac", "tqc", "crossq")
"""Shipped configs of release 0.1 that restated their dataclass's defaults (these algorithms are not in the paper)."""


def names_a_file(config: str) -> bool:
    """Whether a config name is written as a file (a YAML suffix, or a folder that is not a shipped one such as
    ``ablations/``) rather than a shipped name."""
    if config.endswith((".yaml", ".yml")):
        return True
    return (os.sep in config or "/" in config) and not _shipped_resource(config).is_file()


def _shipped_resource(name: str) -> Any:
    return importlib.resources.files(TRAIN_PACKAGE).joinpath(
        "agents", *name.split("/")[:-1], f"{name.split('/')[-1]}.yaml"
    )


def packaged_config(config: str | os.PathLike) -> str | os.PathLike:
    """
    A config file: ``config`` itself, or for a name such as ``ppo_best`` or ``ablations/sac_tuned`` that is not a
    file here, the config of that name shipped in the package (``train/agents/ppo_best.yaml``).
    """
    name = os.fspath(config)
    if os.path.exists(name) or names_a_file(name):
        return config
    return shipped_config(name)


def shipped_config(name: str) -> str:
    """
    The path of the config ``name`` shipped in the package (``train/agents/NAME.yaml``); a name of
    :data:`RENAMED_CONFIGS` gives its new config, with a FutureWarning.

    :raises UserError: no config of that name is shipped
    """
    if name in RENAMED_CONFIGS:
        warnings.warn(
            f"config '{name}' is now '{RENAMED_CONFIGS[name]}' (the same settings); the old name goes in the next "
            "release",
            FutureWarning,
            stacklevel=2,
        )
        name = RENAMED_CONFIGS[name]
    if name in REMOVED_CONFIGS:
        raise UserError(
            f"config '{name}': no longer shipped; it restated {name}'s defaults, which apply when no config is given"
        )
    resource = _shipped_resource(name)
    if not resource.is_file():
        shipped = ", ".join(shipped_config_names())
        raise UserError(f"config '{name}': no such file, and no shipped config of that name (shipped: {shipped})")
    return str(resource)


def shipped_config_names() -> list[str]:
    """The names of the shipped agent configs: ``train/agents/NAME.yaml`` and ``train/agents/ablations/NAME.yaml``."""
    return [*shipped_names("agents"), *(f"ablations/{name}" for name in shipped_names("agents/ablations"))]


def load_config(
    algo: str,
    config: str | os.PathLike | dict[str, Any] | AgentConfig | None = None,
    where: str | None = None,
    **overrides: Any,
) -> AgentConfig:
    """
    The algorithm's config: the paper's defaults, then a YAML file (or dict), then ``overrides``.

    :param algo: an algorithm of :data:`ALGOS`
    :param config: YAML file (flat mapping of field names; an optional ``algo`` key must match, an optional
        ``base`` names the config it starts from), a dict, or a config object
    :param where: how errors name a dict or object source (files are named by their path)
    :param overrides: field values that win over the file (None values are ignored)
    :raises UserError: unknown algorithm, unreadable file, unknown field or a value of the wrong type or range
    """
    check_algo(algo)
    cls = ALGORITHMS[algo].config_class
    where = where or f"{algo} config"
    if isinstance(config, AgentConfig) and not isinstance(config, cls):
        raise UserError(f"{where}: got a {type(config).__name__}, expected a {cls.__name__}")
    if isinstance(config, (str, os.PathLike)):
        config, where = config_file_settings(algo, config), f"config '{config}'"
    elif isinstance(config, dict):
        config = _without_algo(algo, config, where)
    return load_settings(cls, config, where, algo, **overrides)


def config_file_settings(algo: str, config: str | os.PathLike) -> dict[str, Any]:
    """
    The settings of a config file (or of the shipped config of that name) for ``algo``, its ``algo`` key removed.
    A ``base`` key names another config (a shipped name, or a file beside this one) whose settings this file's
    override, so that a variant of a shipped config lists only what it changes. A base may be a config for
    another algorithm whose settings ``algo`` has too (TQC's are SAC's and more, so a TQC config may start
    from a SAC one).

    :raises UserError: no such file or shipped config, invalid YAML, a config for another algorithm, or a ``base``
        that is not a config name, names a config that leads back to this one, or is for an algorithm with
        settings ``algo`` lacks
    """
    return _settings_over_bases(algo, packaged_config(config), f"config '{config}'", bases=())


def _settings_over_bases(algo: str, path: str | os.PathLike, where: str, bases: tuple[str, ...]) -> dict[str, Any]:
    """:func:`config_file_settings` of the file ``path``, with ``bases`` the real paths of the configs above it."""
    # a base's settings must all be ``algo``'s: its algorithm's config class is algo's or a parent of it
    accepted = (
        [name for name, entry in ALGORITHMS.items() if issubclass(ALGORITHMS[algo].config_class, entry.config_class)]
        if bases
        else [algo]
    )
    settings = _without_algo(algo, read_yaml(path), where, accepted)
    if "base" not in settings:
        return settings
    base = settings.pop("base")
    if not isinstance(base, str) or not base:
        raise UserError(f"{where}: base: must name a shipped config or a YAML file, got {base!r}")
    chain = (*bases, os.path.realpath(path))
    try:
        if names_a_file(base):  # beside this file, or absolute
            base = base_path = os.path.join(os.path.dirname(os.fspath(path)), base)
        else:  # a bare name is the shipped config, whatever the current folder holds
            base_path = shipped_config(base)
        if os.path.realpath(base_path) in chain:
            raise UserError(f"'{base}' makes a cycle of bases")
        return {**_settings_over_bases(algo, base_path, f"config '{base}'", chain), **settings}
    except UserError as exc:
        raise UserError(f"{where}: base: {exc}") from None


def _without_algo(algo: str, settings: dict[str, Any], where: str, accepted: list[str] | None = None) -> dict[str, Any]:
    """``settings`` without their ``algo`` key, which must be ``algo`` or one of ``accepted``."""
    settings = dict(settings)
    file_algo = settings.pop("algo", algo)
    if file_algo not in (accepted or [algo]):
        raise UserError(f"{where}: is a config for {file_algo!r}, not {algo!r}")
    return settings


def acting_objects(algo: str, config: AgentConfig, observation_space: Any, action_space: Any, pixels: bool) -> dict:
    """
    SB3 ``custom_objects`` that stand in for every pickled entry of a model file, so that loading a model to act
    unpickles nothing: the spaces and the policy class and kwargs rebuilt from the agent's config, and constant
    stand-ins for what only training reads (schedules, buffers, noise, episode statistics).
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
    from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

    entry = SB3_ALGORITHMS[algo]
    env = SimpleNamespace(observation_space=observation_space, action_space=action_space)
    kwargs = entry.make_kwargs(config, env, pixels)
    policy = kwargs["policy"]
    if isinstance(policy, str):
        policy = entry.sb3_class.policy_aliases[policy]
    policy_kwargs = dict(kwargs["policy_kwargs"])
    if issubclass(entry.sb3_class, OffPolicyAlgorithm) and "use_sde" in kwargs:
        # SAC, TQC and CrossQ hand gSDE to their policy inside policy_kwargs (PPO passes it apart), so the saved
        # policy_kwargs hold it and the actor's layers depend on it
        policy_kwargs["use_sde"] = kwargs["use_sde"]
    return {
        "policy_class": policy,
        "policy_kwargs": policy_kwargs,
        "observation_space": observation_space,
        "action_space": action_space,
        "lr_schedule": _constant_zero,
        "learning_rate": 0.0,
        "clip_range": _constant_zero,
        "action_noise": None,
        "_last_obs": None,
        "_last_episode_starts": None,
        "_last_original_obs": None,
        "ep_info_buffer": None,
        "ep_success_buffer": None,
        "rollout_buffer_class": None,
        "replay_buffer_class": None,
        "replay_buffer_kwargs": {},
        "train_freq": TrainFreq(getattr(config, "train_freq", 1), TrainFrequencyUnit.STEP),
        "target_entropy": -float(np.prod(action_space.shape)),  # SAC/TQC's "auto"
    }


def saved_model_data(path: Path) -> dict[str, Any]:
    """
    The readable JSON of an SB3 model file's ``data`` member, read without unpickling anything; empty when the
    file is damaged (SB3's own load then reports what is wrong).
    """
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return {}
    return data if isinstance(data, dict) else {}


def _constant_zero(_progress_remaining: float) -> float:
    return 0.0


def load_policy(algo: str, path: Path, device: str = "cpu", custom_objects: dict | None = None) -> Any:
    """
    The SB3 model or linear controller in one model file (:meth:`Algorithm.load`).

    :param custom_objects: SB3's: entries of the file to replace rather than unpickle (:func:`acting_objects`)
    """
    return algorithm(algo).load(path, device, custom_objects)


def drop_optimizer_state(path: str | os.PathLike) -> int:
    """
    Empty the optimizer states (Adam's moment estimates) in an SB3 model file, in place; return the bytes saved.

    Acting never reads them, so the policy acts exactly as before, and a model trained on from here starts its
    optimizer afresh. For shipping: the moments of PPO's policy are twice the size of its weights.
    """
    import torch

    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            entries = {info.filename: archive.read(info) for info in archive.infolist()}
    except (OSError, zipfile.BadZipFile) as exc:
        raise UserError(f"model '{path}': not a readable SB3 model file ({exc})") from None
    for name, data in entries.items():
        if name.endswith("optimizer.pth"):
            state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
            state["state"] = {}
            buffer = io.BytesIO()
            torch.save(state, buffer)
            entries[name] = buffer.getvalue()
    size = path.stat().st_size

    def write(tmp: str) -> None:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as archive:
            for name, data in entries.items():
                archive.writestr(name, data)

    atomic_write(path, write)
    return size - path.stat().st_size
