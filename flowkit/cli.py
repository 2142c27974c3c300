"""The ``flowkit`` console script.

Each subcommand lives in its own module under :mod:`flowkit.commands` and
exposes ``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
Commands are imported only when they run, so ``flowkit --help`` stays fast and
a command whose optional dependencies are missing fails alone, with a message.

Exit codes: 0 success, 1 the job failed, 2 bad usage or bad input.
"""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import flowkit
import flowkit.commands


def _command_modules():
    for info in sorted(pkgutil.iter_modules(flowkit.commands.__path__), key=lambda i: i.name):
        if not info.name.startswith("_"):
            yield info.name


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flowkit",
        description="CPU scene flow for point clouds: per-point 3D motion between two scans.",
    )
    parser.add_argument("--version", action="version", version=f"flowkit {flowkit.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _command_modules():
        module = importlib.import_module(f"flowkit.commands.{name}")
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"flowkit {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"flowkit {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
