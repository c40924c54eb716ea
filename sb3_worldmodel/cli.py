"""`sb3-wm`: a thin command line over the library. Each subcommand maps its flags onto one library call."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from sb3_worldmodel.errors import UserError

Handler = Callable[[argparse.Namespace], None]


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows every flag's default and keeps the description's line breaks."""


def _add(subparsers, name: str, help: str, handler: Handler) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(name, help=help, description=help, formatter_class=_HelpFormatter)
    parser.set_defaults(handler=handler)
    return parser


def positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


# --- init-wm ---------------------------------------------------------------------------------------------------
def _init_wm(args: argparse.Namespace) -> None:
    from sb3_worldmodel.world_model import init_world_model

    init_world_model(args.seed).save(args.out)
    print(f"wrote an untrained world model to {args.out}")


def _register_init_wm(subparsers) -> None:
    parser = _add(
        subparsers, "init-wm", "Write an untrained (randomly initialised) world model (Experiment 1).", _init_wm
    )
    parser.add_argument("--out", required=True, help="checkpoint file to write")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random initialisation")


# --- info ------------------------------------------------------------------------------------------------------
def _info(args: argparse.Namespace) -> None:
    import json

    from sb3_worldmodel.world_model import WorldModel

    model = WorldModel.load(args.checkpoint)
    print(json.dumps({"config": model.config.to_dict(), "provenance": model.provenance}, indent=2, default=str))


def _register_info(subparsers) -> None:
    parser = _add(subparsers, "info", "Print a world-model checkpoint's config and provenance as JSON.", _info)
    parser.add_argument("checkpoint", help="world-model checkpoint file")


# --- bench -----------------------------------------------------------------------------------------------------
def _bench(args: argparse.Namespace) -> None:
    from sb3_worldmodel.bench import SECTIONS, run_bench

    unknown = sorted(set(args.sections or []) - set(SECTIONS))
    if unknown:
        raise UserError(f"--sections: unknown section(s) {', '.join(unknown)}; choose from {', '.join(SECTIONS)}")
    markdown = run_bench(args.sections, quick=args.quick).to_markdown()
    print(markdown)
    if args.out:
        from sb3_worldmodel.checkpoint import atomic_write

        atomic_write(args.out, lambda tmp: Path(tmp).write_text(markdown))
        print(f"wrote {args.out}")


def _register_bench(subparsers) -> None:
    parser = _add(
        subparsers,
        "bench",
        "Measure env steps/s (stock vs fast), world-model wrapper cost, encode, collection and VAE training speed.",
        _bench,
    )
    parser.add_argument("--sections", nargs="+", help="run only these sections (default: all)")
    parser.add_argument("--quick", action="store_true", help="fewer steps and repeats: a smoke run, noisier figures")
    parser.add_argument("--out", help="also write the markdown table to this file")


REGISTRARS = [_register_init_wm, _register_info, _register_bench]


def build_parser() -> argparse.ArgumentParser:
    from sb3_worldmodel import __version__

    parser = argparse.ArgumentParser(
        prog="sb3-wm",
        description="World Models for Stable-Baselines3 agents on CarRacing-v3.",
        formatter_class=_HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for register in REGISTRARS:
        register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    try:
        args.handler(args)
    except UserError as exc:
        print(f"sb3-wm {args.command}: error: {exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print(f"sb3-wm {args.command}: interrupted; run the same command again to resume", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
