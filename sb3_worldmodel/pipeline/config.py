"""
The pipeline's settings: a preset (``train/presets/NAME.yaml``), overridden by ``--config``, as one typed
:class:`PipelineConfig`. ``train/`` (presets, experiments, agent settings) ships inside the package as
``sb3_worldmodel.train``, so a regular (non-editable) install runs the pipeline too.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.resources
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sb3_worldmodel.agents.registry import ALGOS, config_file_settings, load_config, names_a_file
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import TRAIN_PACKAGE, read_yaml
from sb3_worldmodel.parallel.backend import BackendConfig
from sb3_worldmodel.settings import NonNegative, Positive, load_settings
from sb3_worldmodel.training.configs import MDRNNTrainConfig, VAETrainConfig


@contextlib.contextmanager
def train_file(*parts: str) -> Iterator[Path]:
    """A file of ``train/`` (``train_file("presets", "quick.yaml")``) as a path on disk."""
    resource = importlib.resources.files(TRAIN_PACKAGE).joinpath(*parts)
    if not resource.is_file():
        raise UserError(f"{'/'.join(('train', *parts))}: not found in the installed sb3_worldmodel package")
    with importlib.resources.as_file(resource) as path:
        yield path


PRESETS = ("smoke", "quick", "cpu", "solve", "full")

AGENT_SECTIONS = {"agents": None, "baseline_agents": "baseline", "wm2_agents": "wm2"}
"""The sections of agent settings and the Table I column each one applies to (None: every column)."""


_SET_BY_PIPELINE = {"data", "out", "vae", "seed", "progress", "device"}
"""Training settings the pipeline fills in itself (not allowed in a preset's vae/mdrnn sections)."""


@dataclass
class PipelineConfig:
    """Everything one pipeline run does. A preset (train/presets/NAME.yaml) fills it; --config overrides it."""

    preset: str = "quick"
    """Name of the preset this config came from (recorded in the report)."""
    experiments: list[Positive[int]] = field(default_factory=lambda: [1, 2, 3, 4, 5, 6])
    """Experiments to run (train/experiments/N_*.yaml); the stages they need run too (3 and 6 need 2's controller)."""
    seed: NonNegative[int] = 0
    """Seed of agent training (data seeds are fixed ranges; evaluation seeds start at 1,000,000)."""
    workers: Positive[int] | None = None
    """Worker processes of collection and evaluation (None: one per CPU core)."""
    fast_env: bool = True
    """Run the fast pixel-identical CarRacing-v3 everywhere (False: gymnasium's own)."""
    wm1_rollouts: Positive[int] = 10_000
    """Random (Brownian) rollouts WM1 is trained on (the paper: 10,000)."""
    wm2_random_rollouts: Positive[int] = 1_000
    """Random rollouts in WM2's data (the paper: 1,000)."""
    wm2_policy_rollouts: Positive[int] = 1_000
    """Rollouts of the WM1 CMA-ES controller in WM2's data (the paper: 1,000)."""
    policy_noise: NonNegative[float] = 0.0
    """Std of Gaussian noise added to the controller's actions while collecting WM2's policy rollouts."""
    rollout_max_steps: Positive[int] | None = None
    """Cut collected rollouts after this many steps (None: CarRacing's 1000)."""
    policy_rollout_max_steps: Positive[int] | None = None
    """Cut WM2's policy rollouts after this many steps (None: ``rollout_max_steps``). A controller that drives
    reaches the fast, late parts of a track only in full-length rollouts."""
    vae: dict[str, Any] = field(default_factory=dict)
    """Overrides of VAE training (`sb3-wm train-vae` flags as fields: epochs, batch_size, max_frames, ...)."""
    mdrnn: dict[str, Any] = field(default_factory=dict)
    """Overrides of MDRNN training (epochs, seq_len, batch_size, ...)."""
    agents: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per algorithm (cmaes, ppo, ddpg), overrides of the paper's settings (the defaults of the config classes in
    sb3_worldmodel.agents, which train/agents/ALGO.yaml document). A ``config`` key names a shipped config
    (``ppo_best``) or a YAML file that the section's other keys override."""
    baseline_agents: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per algorithm, overrides for Table I's baseline column only (CMA-ES on the untrained world model, PPO and
    DDPG on pixels), over ``agents``."""
    wm2_agents: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per algorithm, overrides for the agents trained on WM2 only, over ``agents`` (the WM1 controller that
    collects WM2's data keeps ``agents``)."""
    eval_episodes: Positive[int] = 100
    """Episodes of each final evaluation (fixed seeds 1,000,000 ...; Table I: 100)."""
    runs: Positive[int] = 1
    """Training runs per agent of Table I. 1: the agent, evaluated on the validation split. N > 1: also a study
    (``sb3-wm study``) of N runs, the agent the first of them, each scored on the test split over
    ``eval_episodes`` into ``studies/AGENT/study.json``, which fills Table I's cell in ``sb3-wm results``."""
    eval_max_episode_steps: Positive[int] | None = None
    """Cut evaluation episodes after this many steps (None: CarRacing's 1000). For smoke runs only."""
    device: str = "auto"
    """Torch device of world-model and agent training ("auto": CUDA when available)."""
    backend: str = "process"
    """Where collection, CMA-ES candidates and evaluation episodes run: "process" or "ray" (docs/scaling.md)."""
    ray_address: str | None = None
    """Ray cluster to join (None: RAY_ADDRESS if set, else a local Ray)."""
    task_timeout: Positive[float] | None = None
    """Ray: seconds a task may run before it is retried on another worker."""

    def backend_config(self):
        """The :class:`~sb3_worldmodel.evaluate.BackendConfig` of these settings."""
        return BackendConfig(self.backend, self.ray_address, self.task_timeout)

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str) -> PipelineConfig:
        config = load_settings(cls, data, where)
        config.backend_config()  # a bad backend setting fails here, before any stage runs
        bad = sorted(set(config.experiments) - set(range(1, 7)))
        if bad:
            raise UserError(f"{where}: experiments must be among 1-6, got {bad}")
        for section, column in AGENT_SECTIONS.items():
            agents = getattr(config, section)
            unknown_algos = sorted(set(agents) - set(ALGOS))
            if unknown_algos:
                raise UserError(f"{where}: {section}: unknown algorithm(s) {', '.join(unknown_algos)}")
            for algo in agents:
                try:
                    settings = config.agent_settings(algo, column or "wm1")
                except UserError as exc:
                    raise UserError(f"{where}: {exc}") from None
                load_config(algo, settings, where=f"{where}: {section}: {algo}")
        for section, settings, config_class in (
            ("vae", config.vae, VAETrainConfig),
            ("mdrnn", config.mdrnn, MDRNNTrainConfig),
        ):
            allowed = {f.name for f in dataclasses.fields(config_class)} - _SET_BY_PIPELINE
            unknown = sorted(set(settings) - allowed)
            if unknown:
                raise UserError(
                    f"{where}: {section}: unknown or pipeline-set setting(s) {', '.join(unknown)}; "
                    f"allowed: {', '.join(sorted(allowed))}"
                )
            required = {"data": [], "out": "", "vae": ""} if section == "mdrnn" else {"data": [], "out": ""}
            load_settings(config_class, {**required, **settings}, f"{where}: {section}")
        return config

    def agent_settings(self, algo: str, column: str) -> dict[str, Any]:
        """
        The overrides of ``algo``'s settings for one Table I column (baseline, wm1, wm2): ``agents``, then the
        column's own section. A section with a ``config`` key starts from that config, not from those before it.
        """
        settings: dict[str, Any] = {}
        for section, section_column in AGENT_SECTIONS.items():
            if section_column not in (None, column):
                continue
            overrides = getattr(self, section).get(algo, {})
            if not isinstance(overrides, dict):
                raise UserError(f"{section}: {algo}: must be a mapping of settings, got {overrides!r}")
            overrides = dict(overrides)
            if "config" in overrides:
                name = overrides.pop("config")
                if not isinstance(name, str):
                    raise UserError(f"{section}: {algo}: config: must be the name of a shipped config or a YAML file")
                try:
                    settings = config_file_settings(algo, name)
                except UserError as exc:
                    raise UserError(f"{section}: {algo}: {exc}") from None
            settings.update(overrides)
        return settings

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def load_pipeline_config(
    preset: str = "quick", config_file: str | os.PathLike | None = None, experiments: list[int] | None = None
) -> PipelineConfig:
    """The preset's settings, overridden by ``config_file`` and then by ``experiments``."""
    if preset not in PRESETS:
        raise UserError(f"preset: unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    with train_file("presets", f"{preset}.yaml") as preset_file:
        data = read_yaml(preset_file)
    data["preset"] = preset
    where = f"preset '{preset}'"
    if config_file is not None:
        override = read_yaml(Path(config_file))
        _agent_configs_beside(override, Path(config_file).parent)
        for key, value in override.items():  # one level of merging for the nested sections
            if isinstance(value, dict) and isinstance(data.get(key), dict):
                data[key] = {**data[key], **value}
            else:
                data[key] = value
        where = f"config '{config_file}'"
    if experiments is not None:
        data["experiments"] = experiments
    return PipelineConfig.from_dict(data, where)


def _agent_configs_beside(data: dict[str, Any], folder: Path) -> None:
    """A relative YAML path in an agent section's ``config`` key names a file beside the config that holds it."""
    for section in AGENT_SECTIONS:
        agents = data.get(section)
        for settings in agents.values() if isinstance(agents, dict) else ():
            name = settings.get("config") if isinstance(settings, dict) else None
            if isinstance(name, str) and names_a_file(name) and not os.path.isabs(name):
                settings["config"] = os.path.abspath(folder / name)  # absolute: a resume from elsewhere matches


def read_experiments() -> dict[int, dict[str, Any]]:
    """train/experiments/*.yaml by experiment number."""
    experiments = {}
    folder = importlib.resources.files(TRAIN_PACKAGE) / "experiments"
    for entry in sorted(folder.iterdir(), key=lambda item: item.name):
        if entry.name.endswith(".yaml"):
            with importlib.resources.as_file(entry) as path:
                data = read_yaml(path)
            experiments[int(data["experiment"])] = data
    return experiments
