"""``flowkit distill``: the ZeroFlow distillation pipeline (:mod:`flowkit.train.distill`).

Unlabelled sequences -> teacher pseudo-labels -> FastFlow3D student -> ONNX model and its card.
Every stage resumes where it stopped: run the same command again. The options are those of
``python -m flowkit.train.distill`` and export/distill_and_export.py, defined once in
``flowkit.train.distill.cli.add_arguments``. Needs ``pip install "flowkit[train]"``.
"""
from __future__ import annotations

import sys

NAME = "distill"
HELP = ("Distill a FastFlow3D student from unlabelled sequences (teacher pseudo-labels, no human labels) "
        "and export it to ONNX with its model card.")


def add_arguments(p) -> None:
    # The options come from flowkit.train.distill, and importing that imports torch. The flowkit
    # parser is built for every command, so they are added only when this command's own arguments
    # are parsed (argparse hands them to the sub-parser's parse_known_args): `flowkit predict`
    # imports no torch, and `flowkit distill --help` lists every option.
    parse_known_args = p.parse_known_args
    added = []

    def parse_with_options(args=None, namespace=None):
        if not added:
            try:
                from flowkit.train.distill.cli import add_arguments as add_distill_arguments
            except ImportError as exc:  # no torch: name the extra, as for a command that cannot import
                p.exit(1, f"flowkit {NAME}: {exc}\n")
            add_distill_arguments(p)
            added.append(True)
        parsed, rest = parse_known_args(args, namespace)
        # The command as typed, for the model's summary and card.
        parsed._command_line = ["flowkit", NAME, *(sys.argv[1:] if args is None else args)]
        return parsed, rest

    p.parse_known_args = parse_with_options


def run(args) -> int:
    from flowkit.train.distill.cli import run_from_args

    run_from_args(args, getattr(args, "_command_line", ["flowkit", NAME]))
    return 0
