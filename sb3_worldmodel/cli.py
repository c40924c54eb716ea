"""`sb3-wm`: a thin command line over the library. Each subcommand maps its flags onto one library call."""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import os
import re
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from sb3_worldmodel._version import __version__
from sb3_worldmodel.errors import Terminated, UserError
from sb3_worldmodel.files import atomic_write, check_output_file
from sb3_worldmodel.parallel.backend import BACKENDS, BackendConfig
from sb3_worldmodel.parallel.lifetime import sigterm_as_interrupt


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows every flag's default (unless the help names it, or there is none) and keeps line breaks."""

    def _get_help_string(self, action: argparse.Action) -> str:
        hidden = action.default is None or action.default is False or action.default == argparse.SUPPRESS
        if hidden or "default" in (action.help or ""):
            return action.help or ""
        return super()._get_help_string(action)


COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None]]] = {}
"""Each subcommand: its one-line help, and the function that adds its flags and handler."""


def _command(name: str, help: str) -> Callable:
    """Register a subcommand under ``name``, with ``help`` (its description too), for :func:`build_parser`."""

    def register(add_flags: Callable[[argparse.ArgumentParser], None]) -> Callable[[argparse.ArgumentParser], None]:
        COMMANDS[name] = (help, add_flags)
        return add_flags

    return register


def positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _default(source: Any, name: str) -> Any:
    """The default of a config dataclass field or a function parameter: each default is written once, there."""
    if dataclasses.is_dataclass(source):
        field = next(f for f in dataclasses.fields(source) if f.name == name)
        return field.default if field.default is not dataclasses.MISSING else field.default_factory()
    return inspect.signature(source).parameters[name].default


# --- init-wm ---------------------------------------------------------------------------------------------------
def _init_wm(args: argparse.Namespace) -> None:
    from sb3_worldmodel.models.world_model import init_world_model

    check_output_file(args.out, f"--out '{args.out}'")
    init_world_model(args.seed).save(args.out)
    print(f"wrote an untrained world model to {args.out}")


@_command("init-wm", "Write an untrained (randomly initialised) world model (Experiment 1).")
def _register_init_wm(parser: argparse.ArgumentParser) -> None:
    from sb3_worldmodel.models.defaults import INIT_SEED  # init_world_model's default, without torch

    parser.set_defaults(handler=_init_wm)
    parser.add_argument("--out", required=True, help="checkpoint file to write")
    parser.add_argument(
        "--seed",
        type=_non_negative_int,
        default=INIT_SEED,
        help="seed of the random initialisation",
    )


# --- info ------------------------------------------------------------------------------------------------------
def _info(args: argparse.Namespace) -> None:
    import json

    from sb3_worldmodel.models.world_model import WorldModel

    model = WorldModel.load(args.checkpoint)
    print(json.dumps({"config": model.config.to_dict(), "provenance": model.provenance}, indent=2, default=str))


@_command("info", "Print a world-model checkpoint's config and provenance as JSON.")
def _register_info(parser: argparse.ArgumentParser) -> None:
    parser.set_defaults(handler=_info)
    parser.add_argument("checkpoint", help="world-model checkpoint file")


# --- bench -----------------------------------------------------------------------------------------------------
def _bench(args: argparse.Namespace) -> None:
    from sb3_worldmodel.bench import run_bench

    if args.out:
        check_output_file(args.out, f"--out '{args.out}'")
    markdown = run_bench(args.sections, quick=args.quick).to_markdown()
    print(markdown)
    if args.out:
        atomic_write(args.out, lambda tmp: Path(tmp).write_text(markdown))
        print(f"wrote {args.out}")


@_command(
    "bench", "Measure env steps/s (stock vs fast), world-model wrapper cost, encode, collection and VAE training speed."
)
def _register_bench(parser: argparse.ArgumentParser) -> None:
    from sb3_worldmodel.bench_sections import SECTION_HELP

    parser.set_defaults(handler=_bench)
    listed = "; ".join(f"{name}: {what}" for name, what in SECTION_HELP.items())
    parser.add_argument(
        "--sections",
        nargs="+",
        choices=list(SECTION_HELP),
        metavar="SECTION",
        help=f"run only these sections (default: all). {listed}",
    )
    parser.add_argument("--quick", action="store_true", help="fewer steps and repeats: a smoke run, noisier figures")
    parser.add_argument("--out", help="also write the markdown table to this file")


# --- train / evaluate ------------------------------------------------------------------------------------------
def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def _add_backend_flags(parser: argparse.ArgumentParser, tasks: str) -> None:
    """``--backend``, ``--ray-address``, ``--task-timeout`` (see docs/scaling.md)."""
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        help=f"where {tasks} run: local worker processes (default: process) or Ray actors on this machine or a "
        'cluster (pip install -e ".[ray]"; --workers then counts actors, None: one per cluster CPU); results are '
        "the same",
    )
    parser.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="ray: the cluster to join (auto, HOST:6379 or ray://HOST:10001); None: $RAY_ADDRESS if set, "
        "else a local Ray instance",
    )
    parser.add_argument(
        "--task-timeout",
        type=_positive_float,
        metavar="S",
        help="ray: a task (one episode or rollout) running longer than S seconds is retried on a fresh worker; "
        "3 failures of one task stop the run (default: 600)",
    )


def _backend(args: argparse.Namespace):
    """The :class:`~sb3_worldmodel.parallel.BackendConfig` of the backend flags."""
    return BackendConfig(args.backend or "process", args.ray_address, args.task_timeout)


class _one_line_warnings:
    """Print warnings (e.g. a changed world model) as one ``sb3-wm CMD: warning: ...`` line each."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __enter__(self) -> None:
        import warnings

        self._catcher = warnings.catch_warnings()
        self._catcher.__enter__()

        def show(message, category, filename, lineno, file=None, line=None) -> None:
            print(f"sb3-wm {self.command}: warning: {message}", file=sys.stderr)

        warnings.showwarning = show

    def __exit__(self, *exc_info) -> None:
        self._catcher.__exit__(*exc_info)


def _train_flag_fields() -> list[str]:
    """The config fields with an ``sb3-wm train`` flag: those of every algorithm, then each algorithm's own."""
    from sb3_worldmodel.agents.registry import ALGORITHMS, COMMON_FLAG_FIELDS

    names = [*COMMON_FLAG_FIELDS]
    for record in ALGORITHMS.values():
        names += [name for name in record.flag_fields if name not in names]
    return names


def _train_flag_algos() -> dict[str, list[str]]:
    """Each ``sb3-wm train`` flag that only some algorithms take (by its destination), and those algorithms."""
    from sb3_worldmodel.agents.registry import ALGORITHMS

    def having(name: str) -> list[str]:
        return [algo for algo, record in ALGORITHMS.items() if name in _field_names(record.config_class)]

    on_backend = [algo for algo, record in ALGORITHMS.items() if record.candidate_backend]
    algos = {name: having(name) for name in _train_flag_fields()}
    algos.update(dict.fromkeys(("backend", "ray_address", "task_timeout"), on_backend))
    return {name: names for name, names in algos.items() if len(names) < len(ALGORITHMS)}


def _field_names(cls: type) -> set[str]:
    import dataclasses

    return {field.name for field in dataclasses.fields(cls)}


def _add_config_flags(parser: argparse.ArgumentParser) -> None:
    """
    A flag for each config field of :func:`_train_flag_fields`, built from the field: its type, its docstring as
    help, the algorithms that have it and each one's default.
    """
    import typing

    from sb3_worldmodel.agents.registry import ALGORITHMS
    from sb3_worldmodel.settings import field_docs, value_range

    only = _train_flag_algos()
    for name in _train_flag_fields():
        records = [record for record in ALGORITHMS.values() if name in _field_names(record.config_class)]
        hint = typing.get_type_hints(records[0].config_class, include_extras=True)[name]
        doc = " ".join(field_docs(records[0].config_class)[name].split()).replace("``", "")
        doc = doc[0].lower() + doc[1:] if doc[1:2].islower() else doc
        defaults: dict[Any, list[str]] = {}
        for record in records:
            defaults.setdefault(_default(record.config_class, name), []).append(record.name)
        if len(defaults) == 1:
            (value,) = defaults
            default = f"{value}"
        else:
            default = ", ".join(f"{value} {'/'.join(names)}" for value, names in defaults.items())
        prefix = f"{'/'.join(only[name])}: " if name in only else ""
        parser.add_argument(
            "--" + name.replace("_", "-"),
            type=_non_negative_int if getattr(value_range(hint), "low", 1) == 0 else positive_int,
            metavar=name.split("_")[-1].upper(),
            help=f"{prefix}{doc} None: the config's (default: {default})",
        )


def _train(args: argparse.Namespace) -> None:
    from sb3_worldmodel.agents.registry import ALGORITHMS
    from sb3_worldmodel.agents.train import train_agent
    from sb3_worldmodel.dream import DreamConfig

    for field_name, algos in _train_flag_algos().items():
        if getattr(args, field_name) is not None and args.algo not in algos:
            flag = "--" + field_name.replace("_", "-")
            raise UserError(f"{flag} is for {'/'.join(algos)}, not {args.algo}")
    overrides = {name: getattr(args, name) for name in _train_flag_fields()}
    overrides["max_episode_steps"] = args.max_steps
    if not args.dream and (args.temperature is not None or args.dream_starts is not None):
        raise UserError("--temperature and --dream-starts are for --dream")
    dream = None
    if args.dream:
        dream = DreamConfig(
            temperature=_default(DreamConfig, "temperature") if args.temperature is None else args.temperature,
            starts=args.dream_starts,
            max_episode_steps=args.max_steps or _default(DreamConfig, "max_episode_steps"),
        )
    if args.stock_env:
        overrides["fast_env"] = False
    with _one_line_warnings("train"):
        out = train_agent(
            args.algo,
            args.out,
            world_model=args.wm,
            pixels=args.pixels,
            config=args.config,
            seed=args.seed,
            device=args.device,
            progress_bar=not args.no_progress,
            dream=dream,
            **({"backend": _backend(args)} if ALGORITHMS[args.algo].candidate_backend else {}),
            **overrides,
        )
    print(f"agent in {out}; evaluate it with: sb3-wm evaluate {out}")


@_command(
    "train",
    "Train a CMA-ES controller or an SB3 agent (PPO, DDPG, SAC, TQC, CrossQ) on world-model observations (or an SB3 "
    "agent on pixels) into an agent folder; rerun the same command to resume.",
)
def _register_train(parser: argparse.ArgumentParser) -> None:
    from sb3_worldmodel.agents.registry import ALGOS, shipped_config_names
    from sb3_worldmodel.agents.train import train_agent
    from sb3_worldmodel.dream_config import DreamConfig

    parser.set_defaults(handler=_train)
    parser.add_argument("algo", choices=ALGOS, help="algorithm")
    obs = parser.add_mutually_exclusive_group(required=True)
    obs.add_argument(
        "--wm", metavar="FILE", help="world-model checkpoint (or pretrained:NAME): agents read its [z, h] observations"
    )
    obs.add_argument(
        "--pixels", action="store_true", help="pixel baseline: 2 stacked 64x64 grayscale frames (SB3 algorithms)"
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="agent folder to write (or resume)")
    _add_config_flags(parser)
    parser.add_argument("--seed", type=_non_negative_int, default=_default(train_agent, "seed"), help="run seed")
    parser.add_argument(
        "--config",
        metavar="FILE|NAME",
        help="YAML config over the paper's defaults (its base: key names a config it starts from), or the name "
        "of a shipped one (train/agents/NAME.yaml: " + ", ".join(shipped_config_names()) + ")",
    )
    parser.add_argument(
        "--max-steps",
        type=positive_int,
        metavar="T",
        help="cut training episodes (and dreams) after T steps; None: CarRacing's 1000",
    )
    parser.add_argument(
        "--stock-env", action="store_true", help="gymnasium's CarRacing-v3 instead of the fast pixel-identical one"
    )
    parser.add_argument(
        "--device",
        default=_default(train_agent, "device"),
        help="torch device of networks and world model (auto: CUDA if any)",
    )
    _add_backend_flags(parser, f"{'/'.join(_train_flag_algos()['backend'])}: candidate episodes")
    parser.add_argument(
        "--dream",
        action="store_true",
        help="train inside the world model's dream (the MDN-RNN samples z, reward and done); model selection "
        "stays in the real env, and agent.json counts the real frames",
    )
    parser.add_argument(
        "--temperature",
        type=_positive_float,
        metavar="T",
        help=f"--dream: MDN temperature (logits / T, sigmas x sqrt(T)); None: {_default(DreamConfig, 'temperature')}",
    )
    parser.add_argument(
        "--dream-starts",
        nargs="+",
        metavar="DIR",
        help="--dream: rollout folders whose first frames start the dreams; None: a fresh real reset per dream",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress display")


# --- dream -----------------------------------------------------------------------------------------------------
def _dream(args: argparse.Namespace) -> None:
    from sb3_worldmodel.agents.folder import load_agent
    from sb3_worldmodel.dream import head_metrics, write_dream_video

    if (args.video is None) == (args.heads is None):
        raise UserError("give one of --video FILE (a dream as an mp4) and --heads DIR (reward and done prediction)")
    if args.heads is not None:
        import json

        print(json.dumps(head_metrics(args.wm, args.heads), indent=2))
        return
    policy = None
    if args.agent is not None:
        policy = load_agent(args.agent, check_hash=False)
        if policy.obs_mode != "world_model":
            raise UserError(f"--agent '{args.agent}': a pixel agent cannot act in a dream; give a world-model agent")
    summary = write_dream_video(
        args.wm, args.video, args.steps, args.temperature, args.starts, args.seed, policy, fps=args.fps
    )
    ended = "the done head ended it" if summary["terminated"] else "not ended by the done head"
    print(
        f"wrote {args.video}: {summary['steps']} dream steps, dream return {summary['return']:.1f}, {ended}, "
        f"{summary['real_frames']} real frame(s) used"
    )


@_command(
    "dream",
    "Dream one episode in the world model (the MDN-RNN samples z, reward and done) and write the VAE decoder's "
    "frames as an mp4; or measure its reward and done heads on recorded rollouts.",
)
def _register_dream(parser: argparse.ArgumentParser) -> None:
    # write_dream_video's defaults, without the dream envs (torch, SB3)
    from sb3_worldmodel.dream_config import VIDEO_FPS, VIDEO_SEED, VIDEO_STEPS, VIDEO_TEMPERATURE

    parser.set_defaults(handler=_dream)
    parser.add_argument("wm", metavar="WM", help="world-model checkpoint")
    parser.add_argument("--video", metavar="FILE", help="mp4 file to write")
    parser.add_argument(
        "--heads",
        nargs="+",
        metavar="DIR",
        help="instead: print the reward head's error and the done head's precision and recall on these rollouts",
    )
    parser.add_argument("--steps", type=positive_int, default=VIDEO_STEPS, help="at most")
    parser.add_argument("--temperature", type=_positive_float, default=VIDEO_TEMPERATURE, help="MDN T")
    parser.add_argument(
        "--starts", nargs="+", metavar="DIR", help="rollout folders whose first frames start it; None: a real reset"
    )
    parser.add_argument("--agent", metavar="DIR", help="agent folder that drives; None: a fixed gentle-gas action")
    parser.add_argument("--seed", type=_non_negative_int, default=VIDEO_SEED, help="seed")
    parser.add_argument("--fps", type=positive_int, default=VIDEO_FPS, help="video fps")


def _add_acting_flags(parser: argparse.ArgumentParser) -> None:
    """--stochastic | --deterministic into ``args.deterministic`` (None: as the agent's config says)."""
    acting = parser.add_mutually_exclusive_group()
    acting.add_argument(
        "--stochastic",
        dest="deterministic",
        action="store_false",
        default=None,
        help="sample actions (seeded per episode); default: as the agent's config says (`deterministic`, true "
        "unless set)",
    )
    acting.add_argument(
        "--deterministic",
        dest="deterministic",
        action="store_true",
        default=None,
        help="act with the mean action, whatever the agent's config says",
    )


def _evaluate(args: argparse.Namespace) -> None:
    from sb3_worldmodel.evaluate import compare_with_record, evaluate_folder

    with _one_line_warnings("evaluate"):
        result, path = evaluate_folder(
            args.agent_dir,
            episodes=args.episodes,
            split=args.split,
            seed=args.seed,
            workers=args.workers,
            video_dir=args.video,
            video_episodes=args.video_episodes,
            deterministic=args.deterministic,
            out=args.out,
            which=args.which,
            max_episode_steps=args.max_steps,
            backend=_backend(args),
            progress_bar=not args.no_progress,
        )
    print(f"{args.agent_dir} ({result.extra['algo']}, {result.extra['obs']}, {args.which}): {result.summary()}")
    if (record := compare_with_record(args.agent_dir, result)) is not None:
        print(record)
    print(f"wrote {path}")
    for video in result.extra.get("videos", []):
        print(f"wrote {video}")


@_command(
    "evaluate",
    "Evaluate an agent folder on the first N seeds of a split (validation: every choice; test: reporting only): "
    "mean ± std, per-episode returns to JSON.",
)
def _register_evaluate(parser: argparse.ArgumentParser) -> None:
    from sb3_worldmodel.evaluate import evaluate_folder
    from sb3_worldmodel.seeds import EVALUATION_SPLITS

    parser.set_defaults(handler=_evaluate)
    parser.add_argument(
        "agent_dir", metavar="AGENT_DIR", help="agent folder written by `sb3-wm train`, or pretrained:NAME"
    )
    parser.add_argument(
        "--episodes", type=positive_int, default=_default(evaluate_folder, "episodes"), help="number of episodes"
    )
    tracks = parser.add_mutually_exclusive_group()
    tracks.add_argument(
        "--split",
        choices=EVALUATION_SPLITS,
        default=_default(evaluate_folder, "split"),
        help="seed split whose first N seeds are played: validation (1,000,000 ..; tune and choose on it) or test "
        "(1,500,000 ..; report on it, never choose)",
    )
    tracks.add_argument(
        "--seed", type=_non_negative_int, help="instead of --split, the first episode seed (seeds S .. S+N-1)"
    )
    parser.add_argument("--workers", type=_non_negative_int, help="worker processes; None: one per core, 0: in-process")
    parser.add_argument("--video", metavar="DIR", help="write mp4 videos of the first episode(s) there")
    parser.add_argument(
        "--video-episodes",
        type=_non_negative_int,
        default=_default(evaluate_folder, "video_episodes"),
        help="episodes to film with --video",
    )
    _add_acting_flags(parser)
    parser.add_argument("--out", metavar="FILE", help="results JSON; None: AGENT_DIR/eval.json")
    parser.add_argument(
        "--which",
        choices=["best", "last"],
        default=_default(evaluate_folder, "which"),
        help="model: selection winner or last",
    )
    parser.add_argument(
        "--max-steps", type=positive_int, metavar="T", help="cut episodes after T steps; None: CarRacing's 1000"
    )
    _add_backend_flags(parser, "episodes")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _play(args: argparse.Namespace) -> None:
    from sb3_worldmodel.play import STANDSTILL_SPEED, play

    with _one_line_warnings("play"):
        result = play(
            args.agent_dir,
            args.video,
            seed=args.seed,
            which=args.which,
            max_episode_steps=args.max_steps,
            trace=args.trace,
            deterministic=args.deterministic,
        )
    print(f"{args.agent_dir} on seed {result.seed}: return {result.episode_return:.1f} in {result.length} steps")
    if result.video is not None:
        print(f"wrote {result.video} ({result.frames} frames)")
    if result.trace is not None:
        print(f"wrote {result.trace} ({result.length} frames)")
        if result.standstill is None:
            print("the car never stood still")
        else:
            first, frames = result.standstill
            print(f"longest standstill: {frames} frames from frame {first} (speed below {STANDSTILL_SPEED:g})")


@_command(
    "play",
    "Play one episode as a side-by-side video: the real frame, the VAE's reconstruction and the MDN-RNN's "
    "predicted next frame (world-model agents), with the running score and the actions.",
)
def _register_play(parser: argparse.ArgumentParser) -> None:
    from sb3_worldmodel.play import play

    parser.set_defaults(handler=_play)
    parser.add_argument(
        "agent_dir", metavar="AGENT_DIR", help="agent folder written by `sb3-wm train`, or pretrained:NAME"
    )
    parser.add_argument(
        "--video",
        metavar="FILE",
        help="write FILE.mp4 or FILE.gif; None: show the episode in a window (none with --trace alone)",
    )
    parser.add_argument(
        "--trace",
        metavar="FILE",
        help="also write the episode frame by frame to FILE.csv (speed, CarRacing's action, tiles visited, wheels "
        "on the road) and print its longest standstill; None: no trace",
    )
    parser.add_argument(
        "--seed",
        type=_non_negative_int,
        default=_default(play, "seed"),
        help="episode seed (the first evaluation seed)",
    )
    parser.add_argument(
        "--which", choices=["best", "last"], default=_default(play, "which"), help="model: selection winner or last"
    )
    parser.add_argument(
        "--max-steps", type=positive_int, metavar="T", help="cut the episode after T steps; None: CarRacing's 1000"
    )
    _add_acting_flags(parser)


# --- collect / train-vae / train-mdrnn -------------------------------------------------------------------------
def _non_negative_float(text: str) -> float:
    value = float(text)
    if not (value >= 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text}")
    return value


def _fraction(text: str) -> float:
    value = float(text)
    if not 0 <= value < 1:
        raise argparse.ArgumentTypeError(f"must be in [0, 1), got {text}")
    return value


def _collect(args: argparse.Namespace) -> None:
    from sb3_worldmodel.agents.folder import load_agent
    from sb3_worldmodel.data.collect import CollectConfig, collect_rollouts
    from sb3_worldmodel.data.rollouts import RolloutWorkerError

    if args.policy == "brownian" and args.deterministic is not None:  # both set deterministic: name the flags
        raise UserError("--stochastic/--deterministic: tell an agent --policy how to act; brownian has one way")
    config = CollectConfig(
        out=args.out,
        rollouts=args.rollouts,
        workers=args.workers,
        policy=args.policy,
        noise=args.noise,
        deterministic=args.deterministic,
        max_steps=args.max_steps,
        seed=args.seed,
        stock_env=args.stock_env,
        progress=not args.no_progress,
        backend=_backend(args),
    )
    try:
        with _one_line_warnings("collect"):
            summary = collect_rollouts(config, load_policy=load_agent)
    except RolloutWorkerError as exc:  # a bug or a crash, not a user error: the worker's traceback helps
        print(f"sb3-wm collect: error: {exc}\n{exc.worker_traceback}", file=sys.stderr)
        print("sb3-wm collect: the rollouts already written are kept; run the same command to resume", file=sys.stderr)
        sys.exit(1)
    print(summary)


@_command(
    "collect",
    "Collect CarRacing-v3 rollouts (frames resized to 64x64, actions, rewards) into a folder, one .npz each; "
    "rerun the same command to resume.",
)
def _register_collect(parser: argparse.ArgumentParser) -> None:
    from sb3_worldmodel.data.collect import CollectConfig

    parser.set_defaults(handler=_collect)
    parser.add_argument("--out", required=True, metavar="DIR", help="rollout folder to write (or add to)")
    parser.add_argument(
        "--rollouts", required=True, type=positive_int, metavar="N", help="rollouts; rollout i uses seed S + i"
    )
    parser.add_argument("--workers", type=positive_int, metavar="W", help="worker processes; None: one per CPU core")
    parser.add_argument(
        "--policy",
        default=_default(CollectConfig, "policy"),
        metavar="brownian|AGENT_DIR",
        help="brownian: the paper's random agent (a random walk in the action box); or an agent folder "
        "from `sb3-wm train`, acting as its config says (see --stochastic)",
    )
    parser.add_argument(
        "--noise",
        type=_non_negative_float,
        metavar="SIGMA",
        help="brownian: std of each random-walk step (None: sqrt(1/50)); agent: std of Gaussian noise added to "
        "its actions (None: 0)",
    )
    _add_acting_flags(parser)
    parser.add_argument(
        "--max-steps", type=positive_int, metavar="T", help="cut rollouts after T steps; None: CarRacing's 1000"
    )
    parser.add_argument(
        "--seed",
        type=_non_negative_int,
        default=_default(CollectConfig, "seed"),
        metavar="S",
        help="seed of the first rollout",
    )
    parser.add_argument(
        "--stock-env", action="store_true", help="gymnasium's CarRacing-v3 instead of the fast pixel-identical one"
    )
    _add_backend_flags(parser, "rollouts")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _print_training_result(result, what: str) -> None:
    import math

    best = "training" if not result.history or math.isnan(result.history[-1].get("val_loss", math.nan)) else "val"
    print(
        f"{what} in {result.checkpoint} (best epoch {result.best_epoch} of {result.epochs}, {best} loss "
        f"{result.best_loss:.4g}); last epoch in {result.last_checkpoint}"
        + (f"; skipped {result.skipped_files} unreadable rollout file(s)" if result.skipped_files else "")
    )


def _config_from_args(config_class: type, args: argparse.Namespace) -> Any:
    """A config dataclass from the flags of the same names (``--no-progress``, ``--no-tensorboard`` negated)."""
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(config_class) if hasattr(args, f.name)}
    values["progress"] = not args.no_progress
    values["tensorboard"] = not args.no_tensorboard
    return config_class(**values)


def _add_training_flags(parser: argparse.ArgumentParser, config_class: type) -> None:
    def default(name: str) -> Any:
        return _default(config_class, name)

    parser.add_argument(
        "--data", required=True, nargs="+", metavar="DIR", help="rollout folder(s) written by `sb3-wm collect`"
    )
    parser.add_argument("--epochs", type=positive_int, default=default("epochs"), metavar="E", help="total epochs")
    parser.add_argument(
        "--batch-size", type=positive_int, default=default("batch_size"), metavar="B", help="batch size"
    )
    parser.add_argument("--lr", type=_positive_float, default=default("lr"), help="Adam learning rate")
    parser.add_argument("--device", default=default("device"), help="torch device (auto: CUDA when available)")
    parser.add_argument(
        "--val-fraction",
        type=_fraction,
        default=default("val_fraction"),
        help="fraction of whole rollouts held out for validation (0: none, the best is by training loss)",
    )
    parser.add_argument(
        "--seed", type=_non_negative_int, default=default("seed"), metavar="S", help="seed (init, shuffling, split)"
    )
    parser.add_argument("--no-tensorboard", action="store_true", help="do not write TensorBoard scalars")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars or per-epoch lines")


def _train_vae(args: argparse.Namespace) -> None:
    from sb3_worldmodel.training.vae import VAETrainConfig, train_vae

    config = _config_from_args(VAETrainConfig, args)
    with _one_line_warnings("train-vae"):
        result = train_vae(config)
    _print_training_result(result, "VAE")


@_command(
    "train-vae",
    "Train the VAE on the frames of rollout folders; keeps the best epoch by validation loss, writes "
    "<out>.last.pt, .csv, .tb/ and .recon.png beside it; rerun the same command to resume.",
)
def _register_train_vae(parser: argparse.ArgumentParser) -> None:
    from sb3_worldmodel.training.configs import VAETrainConfig

    parser.set_defaults(handler=_train_vae)
    parser.add_argument("--out", required=True, metavar="FILE", help="VAE checkpoint to write (the best epoch)")
    _add_training_flags(parser, VAETrainConfig)
    parser.add_argument(
        "--max-frames", type=positive_int, metavar="N", help="train on at most N frames per epoch; None: all"
    )
    parser.add_argument(
        "--max-val-frames",
        type=positive_int,
        default=_default(VAETrainConfig, "max_val_frames"),
        metavar="N",
        help="validate on at most N frames",
    )
    parser.add_argument(
        "--kl-tolerance",
        type=_non_negative_float,
        default=_default(VAETrainConfig, "kl_tolerance"),
        help="free bits: KL floor per latent dimension",
    )
    parser.add_argument(
        "--chunk-rollouts",
        type=positive_int,
        default=_default(VAETrainConfig, "chunk_rollouts"),
        metavar="K",
        help="rollouts loaded and shuffled together (memory: ~12 MB per 1000-step rollout, x2 with prefetch)",
    )


def _train_mdrnn(args: argparse.Namespace) -> None:
    from sb3_worldmodel.training.mdrnn import MDRNNTrainConfig, train_mdrnn

    config = _config_from_args(MDRNNTrainConfig, args)
    with _one_line_warnings("train-mdrnn"):
        result = train_mdrnn(config)
    _print_training_result(result, "world model")


@_command(
    "train-mdrnn",
    "Train the MDN-RNN on VAE-encoded rollouts (encodings cached, see --cache-dir) and write the world model "
    "(VAE + MDRNN) that WorldModelObsWrapper loads; rerun the same command to resume.",
)
def _register_train_mdrnn(parser: argparse.ArgumentParser) -> None:
    from sb3_worldmodel.training.configs import MDRNNTrainConfig

    parser.set_defaults(handler=_train_mdrnn)
    parser.add_argument("--vae", required=True, metavar="FILE", help="VAE checkpoint from `sb3-wm train-vae`")
    parser.add_argument("--out", required=True, metavar="FILE", help="world-model checkpoint to write (the best)")
    _add_training_flags(parser, MDRNNTrainConfig)
    parser.add_argument(
        "--seq-len",
        type=positive_int,
        default=_default(MDRNNTrainConfig, "seq_len"),
        metavar="L",
        help="steps per training sequence",
    )
    parser.add_argument(
        "--max-sequences", type=positive_int, metavar="N", help="train on at most N sequences per epoch; None: all"
    )
    parser.add_argument(
        "--max-val-sequences",
        type=positive_int,
        default=_default(MDRNNTrainConfig, "max_val_sequences"),
        metavar="N",
        help="validate on at most N sequences",
    )
    parser.add_argument(
        "--reward-weight",
        type=_non_negative_float,
        default=_default(MDRNNTrainConfig, "reward_weight"),
        help="weight of the reward MSE",
    )
    parser.add_argument(
        "--done-weight",
        type=_non_negative_float,
        default=_default(MDRNNTrainConfig, "done_weight"),
        help="weight of the done BCE",
    )
    parser.add_argument(
        "--max-grad-norm", type=_positive_float, metavar="G", help="clip the gradient norm to G; None: no clipping"
    )
    parser.add_argument(
        "--cache-dir",
        metavar="DIR",
        help="where the VAE encodings are cached; None: beside each data folder when writable, else beside --out",
    )


# --- pipeline / report -----------------------------------------------------------------------------------------
def _experiment_list(text: str) -> list[int]:
    try:
        numbers = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated experiment numbers like 1,2,5, got {text!r}"
        ) from None
    if not numbers or any(n < 1 or n > 6 for n in numbers):
        raise argparse.ArgumentTypeError(f"experiments are numbered 1 to 6, got {text!r}")
    return numbers


def _pipeline(args: argparse.Namespace) -> None:
    from sb3_worldmodel.pipeline.stages import run_pipeline

    run_pipeline(args.preset, args.config, args.out, args.experiments, progress=not args.no_progress)


@_command(
    "pipeline",
    "Run Experiments 1-6 end to end: collect -> train-vae -> train-mdrnn -> agents -> evaluate for WM1, then\n"
    "iteration 2 (WM1 controller + random rollouts -> WM2 -> agents -> evaluate), then the report.\n"
    "Completed stages are skipped, so the same command resumes a killed run.",
)
def _register_pipeline(parser: argparse.ArgumentParser) -> None:
    from sb3_worldmodel.pipeline.config import PRESETS
    from sb3_worldmodel.pipeline.stages import run_pipeline

    parser.set_defaults(handler=_pipeline)
    parser.add_argument(
        "--preset",
        choices=PRESETS,
        default=_default(run_pipeline, "preset"),
        help="sizes: smoke (tests, ~3 min), quick (~15 min), cpu (~90 min on 2 cores), solve (1.7 to 3.5 h on 2 "
        "cores in its two measured runs: CMA-ES aimed at 900 within 2M env frames), full (the paper's scale)",
    )
    parser.add_argument("--config", help="YAML file whose settings override the preset's (see train/presets/)")
    parser.add_argument("--out", help="run folder (default: runs/PRESET)")
    parser.add_argument(
        "--experiments", type=_experiment_list, help="comma-separated subset, e.g. 1,2,5 (default: the preset's)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (for logs)")


def _study(args: argparse.Namespace) -> None:
    from sb3_worldmodel.stats import ScoreSummary
    from sb3_worldmodel.study import StudyConfig, run_study

    overrides = {name: getattr(args, name) for name in ("timesteps", "generations") if getattr(args, name) is not None}
    config = StudyConfig(
        recipe=args.recipe,
        out=args.out or os.path.join("studies", f"{Path(args.recipe).stem}-{_model_stem(args.wm, args.pixels)}"),
        world_model=args.wm,
        pixels=args.pixels,
        algo=args.algo,
        runs=args.runs,
        first_seed=args.seed,
        episodes=args.episodes,
        split=args.split,
        adopt=args.adopt or [],
        name=args.name,
        result=args.result,
        table1_column=args.table1,
        eval_workers=args.workers,
        backend=args.backend or "process",
        ray_address=args.ray_address,
        overrides=overrides,
        progress_bar=not args.no_progress,
    )
    with _one_line_warnings("study"):
        result, path = run_study(config)
    summary = ScoreSummary.from_dict(result["summary"])
    means = ", ".join(f"{m:.1f}" for m in summary.run_means)
    if summary.runs > 1:
        scores = f"mean {summary.mean}, IQM {summary.iqm} (95% intervals over runs); run means {means}"
    else:
        scores = f"mean {summary.mean.value:.1f}, IQM {summary.iqm.value:.1f} (one run: no interval over runs)"
    print(
        f"{result['name']}: {summary.runs} x {summary.episodes} {result['split']} episodes: {scores}; "
        f"{summary.tail_share:.0%} of tracks under {summary.tail_threshold:g}, worst {summary.worst:.1f}"
    )
    print(f"wrote {path}" + (f" and {config.result}" if config.result else ""))


def _model_stem(world_model: str | None, pixels: bool) -> str:
    return "pixels" if pixels or world_model is None else Path(world_model.removeprefix("pretrained:")).stem


@_command(
    "study",
    "Train a recipe N times (resumable run by run, or one Ray task per run), score each run on the test split and "
    "write one result file: per-run returns, frames, wall time, and the mean and IQM over runs with 95 percent "
    "bootstrap intervals (rliable), the tail and the worst tracks.",
)
def _register_study(parser: argparse.ArgumentParser) -> None:
    from sb3_worldmodel.seeds import EVALUATION_SPLITS
    from sb3_worldmodel.study import StudyConfig

    def default(name: str) -> Any:
        return _default(StudyConfig, name)

    parser.set_defaults(handler=_study)
    parser.add_argument("recipe", metavar="RECIPE", help="agent config: a shipped name (train/agents/) or a YAML file")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--wm", metavar="FILE", help="world-model checkpoint (or pretrained:NAME) the agents read")
    source.add_argument("--pixels", action="store_true", help="pixel baselines (SB3 algorithms)")
    parser.add_argument("--out", metavar="DIR", help="study folder; None: studies/RECIPE-WORLDMODEL")
    parser.add_argument("--runs", type=positive_int, default=default("runs"), help="independent training runs")
    parser.add_argument(
        "--seed", type=_non_negative_int, default=default("first_seed"), help="seed of the first trained run"
    )
    parser.add_argument(
        "--episodes", type=positive_int, default=default("episodes"), help="evaluation episodes per run"
    )
    parser.add_argument(
        "--split", choices=EVALUATION_SPLITS, default=default("split"), help="split the runs are scored on"
    )
    parser.add_argument(
        "--adopt",
        nargs="+",
        metavar="AGENT_DIR",
        help="finished agent folders (or pretrained:NAME) taken as runs instead of training them",
    )
    parser.add_argument("--algo", help="algorithm; None: the recipe's algo key")
    parser.add_argument("--timesteps", type=positive_int, help="SB3 algorithms: override the recipe's env steps")
    parser.add_argument("--generations", type=positive_int, help="cmaes: override the recipe's generations")
    parser.add_argument("--name", help="the study's name in its result file; None: 'RECIPE on WORLDMODEL'")
    parser.add_argument("--result", metavar="FILE", help="also write the result file here (e.g. results/NAME.json)")
    parser.add_argument(
        "--table1",
        choices=("baseline", "WM1", "WM2"),
        help="the column of the paper's Table I this study fills, in its algorithm's row (sb3-wm results)",
    )
    parser.add_argument("--workers", type=_non_negative_int, help="evaluation worker processes; None: one per core")
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        help="process (default): runs one after another here; ray: one Ray task per run, on this machine or a "
        'cluster (pip install -e ".[ray]")',
    )
    parser.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="ray: the cluster to join (auto, HOST:6379 or ray://HOST:10001); None: $RAY_ADDRESS if set, "
        "else a local Ray instance",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress display")


def _results(args: argparse.Namespace) -> None:
    from sb3_worldmodel.results import write_results_page

    for number, doc in enumerate(args.doc):
        figure = args.figure if number == 0 else None
        changed = write_results_page(args.results, doc, check=args.check, figure=figure)
        if args.check and changed:
            raise UserError(f"{doc}: out of date with {args.results}; run `sb3-wm results`")
        print(f"{doc}: {'rewritten' if changed else 'up to date'}")


@_command(
    "results",
    "Regenerate the generated tables of docs/results.md and README.md (between their <!-- results:NAME --> lines) "
    "from the study result files, and the performance-profile figure.",
)
def _register_results(parser: argparse.ArgumentParser) -> None:
    from sb3_worldmodel.results import PAGES, write_results_page

    parser.set_defaults(handler=_results)
    parser.add_argument(
        "--results", metavar="DIR", default=_default(write_results_page, "results_dir"), help="result files"
    )
    parser.add_argument("--doc", metavar="FILE", nargs="+", default=list(PAGES), help="pages to update")
    parser.add_argument(
        "--figure",
        metavar="FILE.png",
        default=_default(write_results_page, "figure"),
        help="performance profiles of the test-split studies; '' for none",
    )
    parser.add_argument("--check", action="store_true", help="change nothing; exit 2 if the page is out of date")


def _report(args: argparse.Namespace) -> None:
    from sb3_worldmodel.pipeline.report import write_report

    print(f"wrote {write_report(args.run_dir)}")


@_command("report", "Write RUN_DIR/report.md: Table I beside the paper's, Figs. 4-5, time per stage.")
def _register_report(parser: argparse.ArgumentParser) -> None:
    parser.set_defaults(handler=_report)
    parser.add_argument("run_dir", help="a run folder written by sb3-wm pipeline")


def _curves(args: argparse.Namespace) -> None:
    import numpy as np

    from sb3_worldmodel.curves import plot_learning_curves, read_learning_curve

    curves = [read_learning_curve(folder) for folder in args.agent_dirs]
    if args.out is not None:
        check_output_file(args.out, "--out")
        print(f"wrote {plot_learning_curves(curves, args.out, args.threshold)}")
    for curve in curves:
        if not curve.steps.size:
            print(f"{curve.label}: no model-selection check yet")
            continue
        best = int(np.argmax(curve.selection_mean))
        first = curve.first_reaching(args.threshold)
        reached = "never" if first is None else f"first at {first:,} {curve.unit}"
        print(
            f"{curve.label}: best selection mean {curve.selection_mean[best]:.1f} at {int(curve.steps[best]):,} "
            f"{curve.unit}; >= {args.threshold:g}: {reached}"
        )


@_command(
    "curves",
    "Learning curves of agent folders (env steps, or decisions where an agent holds each action, against mean return) "
    "and the steps each took to reach a score.",
)
def _register_curves(parser: argparse.ArgumentParser) -> None:
    from sb3_worldmodel.curves import plot_learning_curves

    parser.set_defaults(handler=_curves)
    parser.add_argument("agent_dirs", nargs="+", metavar="AGENT_DIR", help="agent folders (or pretrained:NAME)")
    parser.add_argument("--out", metavar="FILE.png", help="write the figure here; None: print the summary only")
    parser.add_argument(
        "--threshold",
        type=float,
        default=_default(plot_learning_curves, "threshold"),
        help="the score whose first reaching is reported (and drawn)",
    )


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """
    The ``sb3-wm`` parser: every command with its flags, or, for ``command``, that command's flags only (the others
    get their one-line help). A command's flags show defaults read from the modules that run it, so building only
    the command at hand imports only what it needs: ``sb3-wm --help`` imports neither torch nor SB3.
    """
    parser = argparse.ArgumentParser(
        prog="sb3-wm",
        description="World Models for Stable-Baselines3 agents on CarRacing-v3.",
        formatter_class=_HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (help, add_flags) in COMMANDS.items():
        subparser = subparsers.add_parser(name, help=help, description=help, formatter_class=_HelpFormatter)
        if command in (None, name):
            add_flags(subparser)
    return parser


def _command_in(argv: Sequence[str]) -> str:
    """The command that ``argv`` runs: its first word that is not an option ("" when there is none)."""
    return next((word for word in argv if not word.startswith("-")), "")


_PARAMETER_FLAGS: dict[str, dict[str, str]] = {
    "train": {"out_dir": "--out"},
    "evaluate": {"video_dir": "--video"},
}
"""Per command, the library parameters its flags set under other names (``--out`` sets train_agent's ``out_dir``):
the library's errors name the parameter, the command line says the flag. A parameter named like its flag
(``max_steps``, ``--max-steps``) is left as it is."""


def _in_flags(message: str, command: str) -> str:
    """A library error's message as ``command`` says it: each parameter of :data:`_PARAMETER_FLAGS` as its flag."""
    for parameter, flag in _PARAMETER_FLAGS.get(command, {}).items():
        message = re.sub(rf"\b{parameter}\b", flag, message)
    return message


def main(argv: Sequence[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(_command_in(argv)).parse_args(argv)
    try:
        with sigterm_as_interrupt():
            args.handler(args)
    except UserError as exc:
        print(f"sb3-wm {args.command}: error: {_in_flags(str(exc), args.command)}", file=sys.stderr)
        sys.exit(2)
    except BrokenPipeError:  # whoever read the output has gone (`| head`): stop quietly, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit's flush
        sys.exit(128 + signal.SIGPIPE)
    except OSError as exc:  # a file system refusal the checks before the work could not foresee (disk full, ...)
        where = f"'{exc.filename}': " if exc.filename else ""
        print(f"sb3-wm {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt as exc:
        how = "terminated" if isinstance(exc, Terminated) else "interrupted"
        print(f"sb3-wm {args.command}: {how}; run the same command again to resume", file=sys.stderr)
        sys.exit(128 + (signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT))


if __name__ == "__main__":
    main()
