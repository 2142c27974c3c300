"""``flowkit export-stream``: the streaming pair (X.encoder.onnx, X.decoder.onnx) of a FastFlow3D model."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from flowkit.fileutil import check_output_path

NAME = "export-stream"
HELP = "Write the streaming pair (X.encoder.onnx, X.decoder.onnx) of a FastFlow3D model, for flowkit.FlowStream."

EPILOG = """\
examples:
  flowkit export-stream models/zeroflow.onnx                  # from the exported model: written next to it
  flowkit export-stream student.pt -o models/zeroflow.onnx    # from a training checkpoint
  flowkit export-stream cpu -o /tmp/cpu.onnx                  # a config name: random weights (seed 0)

From an exported X.onnx the weights are carried over from the file itself and
the pair is checked against it on the real pair a (a sim pair when the shared
data is absent). From a checkpoint or a config name the pair is checked against
the torch model; when -o names an existing model, its flowkit metadata is
copied into the pair and its config must match. FlowStream and
Estimator.stream() load the pair next to X.onnx.
Needs torch and onnx: pip install "flowkit[train]".
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = EPILOG
    p.add_argument("source", help="an exported model X.onnx (its weights are carried over; writes next to it), "
                   "a training checkpoint (.pt, flowkit.train.train_loop), or a config name "
                   "(a name in flowkit.train.student.CONFIGS, e.g. 'cpu') for random weights")
    p.add_argument("-o", "--output", help="path of the one-graph model the pair belongs to, e.g. "
                   "models/zeroflow.onnx (needed unless SOURCE is an .onnx file)")


def run(args) -> int:
    source = args.source
    from_onnx = source.endswith(".onnx")
    if from_onnx:
        if args.output and Path(args.output).resolve() != Path(source).resolve():
            raise ValueError("with an .onnx SOURCE the pair is written next to it; leave out -o")
        if not Path(source).is_file():
            raise FileNotFoundError(f"model file not found: {source}")
    elif not args.output:
        raise ValueError("-o/--output is required for a checkpoint or config name")
    else:
        check_output_path("--output", args.output, directory=False)
    try:
        import onnx  # noqa: F401
    except ImportError:
        print(f'flowkit {NAME}: error: needs the onnx package: pip install "flowkit[train]"', file=sys.stderr)
        return 1
    from flowkit.train.export import stream
    from flowkit.train.student import CONFIGS

    if not from_onnx and source not in CONFIGS and not Path(source).is_file():
        raise FileNotFoundError(f"{source}: no such checkpoint file, and not a config name "
                                f"(one of {', '.join(sorted(CONFIGS))})")
    try:
        if from_onnx:
            enc, dec = stream.export_from_onnx(source)
        else:
            enc, dec = stream.export_stream(stream.load_student(source), args.output)
    except RuntimeError as exc:  # the written graphs do not match the model: nothing was written
        print(f"flowkit {NAME}: error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {enc} and {dec}")
    return 0
