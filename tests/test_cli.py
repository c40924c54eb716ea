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


_HELP_IMPORTS = """
import contextlib, io, sys
import gymnasium as gym
from sb3_worldmodel.cli import main
from sb3_worldmodel.envs import FAST_ENV_ID
with contextlib.redirect_stdout(io.StringIO()) as out, contextlib.suppress(SystemExit):
    main(["--help"])
assert "train-mdrnn" in out.getvalue(), out.getvalue()
gym.spec(FAST_ENV_ID)  # importing the package registered the fast env
print(" ".join(name for name in ("torch", "stable_baselines3", "Box2D", "pygame", "cma") if name in sys.modules))
"""


def test_top_level_help_and_the_package_import_none_of_the_heavy_libraries():
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", _HELP_IMPORTS], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == ""


_COMMAND_HELPS_IMPORTS = """
import argparse, importlib.abc, sys

class Refuse(importlib.abc.MetaPathFinder):
    '''Refuses the first import of a module under ``names`` (and remembers it, should someone catch the error).'''

    def __init__(self, *names):
        self.names, self.refused = names, []

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in self.names:
            self.refused.append(name)
            raise ImportError(f"{name}: refused, a command's --help must not import it")

refuse = Refuse("torch", "stable_baselines3", "sb3_contrib", "Box2D", "pygame", "cma", "cv2")
sys.meta_path.insert(0, refuse)
import sb3_worldmodel  # registers the fast env, which imports gymnasium's core: no more of gymnasium after it
refuse.names += ("gymnasium",)
from sb3_worldmodel import cli
for name in cli.COMMANDS:
    parser = cli.build_parser(name)
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    text = action.choices[name].format_help()
    assert text.startswith(f"usage: sb3-wm {name}") and "--help" in text, (name, text)
print(" ".join(refuse.refused))
"""


def test_every_command_help_imports_none_of_the_heavy_libraries():
    # sb3-wm COMMAND --help reads its defaults from the library, from modules that import torch, SB3, OpenCV and
    # the rest of gymnasium (Box2D, pygame) only in the functions that need them
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", _COMMAND_HELPS_IMPORTS], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == ""


def test_a_command_builds_its_own_flags_and_only_the_one_help_of_the_others():
    parser = build_parser("evaluate")
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    flags = {name: {a.dest for a in sub._actions} for name, sub in action.choices.items()}
    assert {"episodes", "workers"} <= flags["evaluate"] and flags["train"] == {"help"}
    assert set(flags) == set(subparsers())  # every command is still listed, with its help


@pytest.mark.parametrize("command", ["evaluate", "play"])
def test_evaluate_and_play_act_as_the_agent_says_unless_a_flag_says_otherwise(command, capsys):
    parser = subparsers()[command]
    flags = ([], ["--stochastic"], ["--deterministic"])
    assert [parser.parse_args(["run", *given]).deterministic for given in flags] == [None, False, True]
    with pytest.raises(SystemExit):
        parser.parse_args(["run", "--stochastic", "--deterministic"])
    assert "not allowed with argument" in capsys.readouterr().err


def test_train_flags_are_generated_from_each_algorithms_config_fields():
    from sb3_worldmodel.agents.registry import ALGORITHMS
    from sb3_worldmodel.settings import field_docs

    parser = subparsers()["train"]
    actions = {action.dest: action for action in parser._actions}
    for record in ALGORITHMS.values():
        docs = field_docs(record.config_class)
        for name in record.flag_fields:
            action = actions[name]
            assert action.option_strings == ["--" + name.replace("_", "-")]
            assert docs[name].split()[1] in action.help, (name, action.help)  # the field's own words
            assert f"{_default_of(record.config_class, name)}" in action.help  # and its default
    # a flag only some algorithms have says which, and the others refuse it by name
    assert actions["popsize"].help.startswith("cmaes: candidates per generation")
    assert actions["timesteps"].help.startswith("crossq/ddpg/ppo/sac/tqc: total env steps")
    assert actions["workers"].type(0) == 0 and actions["trials"].type("2") == 2
    with pytest.raises(argparse.ArgumentTypeError):
        actions["trials"].type("0")


def _default_of(cls, name):
    return next(f.default for f in dataclasses.fields(cls) if f.name == name)


def test_no_module_outside_the_registry_asks_for_an_algorithm_by_name():
    # what differs between algorithms is a field of their record (sb3_worldmodel.agents.registry.Algorithm)
    import re
    from pathlib import Path

    import sb3_worldmodel

    package = Path(sb3_worldmodel.__file__).parent
    dispatch = re.compile(r"""(==|!=|\bin)\s*\(?["'](cmaes|ppo|ddpg|sac|tqc|crossq)["']""")
    found = [
        f"{path.relative_to(package)}:{number}: {line.strip()}"
        for path in sorted(package.rglob("*.py"))
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if dispatch.search(line)
    ]
    assert found == []
