"""The command line is a thin layer: every flag's default is the library's (written once, there), and shown."""

from __future__ import annotations

import argparse
import dataclasses
import inspect

import pytest

from sb3_worldmodel.agents.train import train_agent
from sb3_worldmodel.cli import _HelpFormatter, build_parser
from sb3_worldmodel.data.collect import CollectConfig
from sb3_worldmodel.dream import write_dream_video
from sb3_worldmodel.evaluate import evaluate_folder
from sb3_worldmodel.models.world_model import init_world_model
from sb3_worldmodel.pipeline.stages import run_pipeline
from sb3_worldmodel.play import play
from sb3_worldmodel.training.mdrnn import MDRNNTrainConfig
from sb3_worldmodel.training.vae import VAETrainConfig

LIBRARY = {
    "init-wm": init_world_model,
    "train": train_agent,
    "evaluate": evaluate_folder,
    "dream": write_dream_video,
    "collect": CollectConfig,
    "train-vae": VAETrainConfig,
    "train-mdrnn": MDRNNTrainConfig,
    "pipeline": run_pipeline,
    "play": play,
}
"""The library function or config dataclass behind each subcommand."""


def library_defaults(source) -> dict:
    if dataclasses.is_dataclass(source):
        return {
            f.name: f.default if f.default is not dataclasses.MISSING else f.default_factory()
            for f in dataclasses.fields(source)
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        }
    return {name: p.default for name, p in inspect.signature(source).parameters.items() if p.default is not p.empty}


def subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


@pytest.mark.parametrize("command", sorted(LIBRARY))
def test_flag_defaults_are_the_librarys(command):
    defaults = library_defaults(LIBRARY[command])
    checked = 0
    for action in subparsers()[command]._actions:
        if action.dest in defaults and action.default is not None and not isinstance(action.default, bool):
            assert action.default == defaults[action.dest], f"{command} --{action.dest}"
            checked += 1
    assert checked >= 1


def test_help_shows_zero_defaults():
    text = subparsers()["init-wm"].format_help()
    assert "(default: 0)" in text
    assert issubclass(_HelpFormatter, argparse.ArgumentDefaultsHelpFormatter)
