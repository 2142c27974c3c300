"""``flowkit quantize``: int8 copy of a model (onnxruntime static QDQ, calibrated on sim frames)."""
from __future__ import annotations

import argparse
from pathlib import Path

from flowkit.fileutil import check_output_path

NAME = "quantize"
HELP = "Write an int8 (static QDQ, S8S8 or U8S8) copy of a flowkit model, calibrated on synthetic frames."

EPILOG = """\
examples:
  flowkit quantize models/zeroflow.onnx -o models/zeroflow.int8.onnx
  flowkit bench --model models/zeroflow.onnx --model models/zeroflow.int8.onnx --sizes 50k

Only the U-Net convolutions are quantized (coordinates and the flow head stay
float32). The output keeps the flowkit metadata, so flowkit.Estimator and
`flowkit predict --model` load it unchanged. After writing, the command
scores both models (Bucket Normalized EPE) on the sim test split and on the
real pair a, and prints the two tables; calibration uses the val split.
--scheme u8s8 (uint8 activations, int8 weights) is the form onnxruntime's
AVX2 int8 kernels take; s8s8 needs VNNI for its fast kernels.
Needs the onnx package: pip install "flowkit[train]".
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = EPILOG
    p.add_argument("model", help="flowkit ONNX model (float32)")
    p.add_argument("-o", "--output", required=True, help="path of the int8 model to write")
    p.add_argument("--sequences", type=int, default=4, metavar="N",
                   help="sim sequences (val split) for calibration (default: %(default)s)")
    p.add_argument("--frames", type=int, default=3, metavar="N",
                   help="frames per calibration sequence (default: %(default)s)")
    p.add_argument("--method", choices=("minmax", "percentile"), default="minmax",
                   help="activation range calibration (default: %(default)s)")
    p.add_argument("--scheme", choices=("s8s8", "u8s8"), default="s8s8",
                   help="int8 activations (s8s8) or uint8 activations (u8s8, for AVX2 without VNNI); "
                        "weights are int8 either way (default: %(default)s)")
    p.add_argument("--check-sequences", type=int, default=2, metavar="N",
                   help="sim test sequences for the float vs int8 quality check (default: %(default)s)")
    p.add_argument("--no-check", action="store_true", help="skip the float vs int8 comparison")


def run(args) -> int:
    from flowkit import quantize as q

    if args.sequences < 1 or args.frames < 2:
        raise ValueError("--sequences must be >= 1 and --frames >= 2")
    # Checked before quantizing, so a bad value does not leave a written model behind an exit 2.
    if not args.no_check and args.check_sequences < 1:
        raise ValueError(f"--check-sequences must be >= 1 (or pass --no-check), got {args.check_sequences}")
    src, dst = Path(args.model), Path(args.output)
    if src.resolve() == dst.resolve():
        raise ValueError("--output must differ from the input model")
    check_output_path("--output", args.output, directory=False)
    try:
        import onnx  # noqa: F401
    except ImportError:
        print('flowkit quantize: error: needs the onnx package: pip install "flowkit[train]"')
        return 1
    print(f"calibrating on {args.sequences} sim sequences x {args.frames - 1} pairs ...", flush=True)
    meta = q.quantize(src, dst, sequences=args.sequences, frames=args.frames, calibrate_method=args.method,
                      scheme=args.scheme, progress=True)
    print(f"wrote {dst} ({dst.stat().st_size / 1e6:.2f} MB, from {src.stat().st_size / 1e6:.2f} MB); "
          f"scheme {meta.quantization['scheme']}, ops {meta.quantization['op_types']}")
    if not args.no_check:
        print("checking: Bucket Normalized EPE of both models on the sim test split and the real pair ...", flush=True)
        print(q.quality_table(q.quality(src, dst, sequences=args.check_sequences)))
    return 0
