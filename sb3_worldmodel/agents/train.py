"""``sb3-wm train``: one entry point for every algorithm of the registry, into a resumable agent folder."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from sb3_worldmodel.agents.configs import AgentConfig
from sb3_worldmodel.agents.folder import agent_file_mtime, mark_failed
from sb3_worldmodel.agents.registry import algorithm, load_config
from sb3_worldmodel.dream_config import DreamConfig
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import check_output_dir, not_a_file, resolve_path
from sb3_worldmodel.parallel.backend import BackendConfig


def train_agent(
    algo: str,
    out_dir: str | os.PathLike,
    world_model: str | os.PathLike | None = None,
    pixels: bool = False,
    config: str | os.PathLike | dict[str, Any] | AgentConfig | None = None,
    seed: int = 0,
    device: str = "auto",
    progress_bar: bool = True,
    backend: BackendConfig | None = None,
    dream: DreamConfig | None = None,
    **overrides: Any,
) -> Path:
    """
    Train an agent into ``out_dir`` (``sb3-wm train``); rerunning on the same folder resumes it.

    :param algo: an algorithm of :data:`~sb3_worldmodel.agents.registry.ALGOS`
    :param out_dir: the agent folder
    :param world_model: world-model checkpoint (observations [z, h]); exclusive with ``pixels``
    :param pixels: the pixel baseline (2 stacked 64x64 grayscale frames); SB3 algorithms only
    :param config: YAML file, dict or config object over the paper's defaults
    :param seed: run seed (model initialisation, training episodes)
    :param device: torch device of the networks and world model ("auto": CUDA when available)
    :param progress_bar: show a progress display
    :param backend: where an algorithm with candidates (CMA-ES) scores them (None: local worker processes; see
        docs/scaling.md)
    :param dream: train inside the world model's dream (model selection stays in the real env)
    :param overrides: config fields that win over ``config`` (None values ignored)
    :return: the agent folder
    """
    # torch here, not above: sb3-wm train --help reads this signature's defaults without it
    from sb3_worldmodel.models.device import resolve_device
    from sb3_worldmodel.wrappers import load_world_model

    record = algorithm(algo)
    if (world_model is None) == (not pixels):
        raise UserError("world_model or pixels: give one, not both or neither")
    if dream is not None and pixels:
        raise UserError("pixels: not with dream (a dream is the world model's)")
    if pixels and not record.on_pixels:
        raise UserError(f"pixels: {algo} ({record.title}) trains on world-model observations [z, h] only")
    if world_model is not None:
        world_model = resolve_path(world_model)
    if world_model is not None and (reason := not_a_file(world_model)):
        raise UserError(f"world-model checkpoint '{world_model}': {reason}")
    if seed < 0:
        raise UserError(f"seed must be >= 0, got {seed}")
    check_output_dir(out_dir, f"out_dir '{out_dir}'")
    cfg = load_config(algo, config, **overrides)
    if backend is not None and backend.name != "process" and not record.candidate_backend:
        raise UserError(f"backend {backend.name} is for algorithms that score candidates on workers, not {algo}")
    torch_device = resolve_device(device)
    if world_model is not None:
        load_world_model(world_model)  # a bad file fails now, before the agent folder is written
    before = agent_file_mtime(Path(out_dir))
    try:
        return record.train(
            Path(out_dir),
            world_model,
            cfg,
            seed=seed,
            device=torch_device,
            progress_bar=progress_bar,
            backend=backend,
            dream=dream,
        )
    except BaseException as exc:
        mark_failed(Path(out_dir), exc, before)
        raise
