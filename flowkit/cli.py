"""The ``flowkit`` console script.

Each subcommand lives in its own module under :mod:`flowkit.commands` and
exposes ``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
Every command module is imported to build the parser, so command modules keep
heavy imports inside ``run``. A module that fails to import (ImportError, e.g.
a missing optional dependency) does not break the others: its command is
still listed and, when run, prints the import error and exits 1.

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


def _command_name(module: str) -> str:
    """The command of a module that could not be imported: its name, dashed (export_stream -> export-stream)."""
    return module.replace("_", "-")


def _unavailable(name: str, exc: ImportError):
    """A placeholder for a command whose module failed to import: it reports why when run."""
    def run(args) -> int:
        print(f"flowkit {_command_name(name)}: unavailable: importing flowkit.commands.{name} failed: {exc}",
              file=sys.stderr)
        return 1

    def add_arguments(p):
        p.add_argument("args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)

    return f"(unavailable: {exc})", add_arguments, run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flowkit",
        description="CPU scene flow for point clouds: per-point 3D motion between two scans.",
    )
    parser.add_argument("--version", action="version", version=f"flowkit {flowkit.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _command_modules():
        try:
            module = importlib.import_module(f"flowkit.commands.{name}")
            cmd, help_text, add_arguments, run = module.NAME, module.HELP, module.add_arguments, module.run
        except ImportError as exc:  # e.g. a missing optional dependency: only this command fails
            cmd = _command_name(name)
            help_text, add_arguments, run = _unavailable(name, exc)
        p = sub.add_parser(cmd, help=help_text, description=help_text)
        add_arguments(p)
        p.set_defaults(_run=run)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except (ValueError, TypeError, OSError) as exc:  # bad input, a missing file, a path that is a directory, ...
        print(f"flowkit {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:  # a missing optional dependency: the message names the extra
        print(f"flowkit {args.command}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"flowkit {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
