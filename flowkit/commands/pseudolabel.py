"""``flowkit pseudolabel``: label unlabelled sequences with a teacher, resumably.

DATA_DIR is a sequence-format directory (``manifest.json``, see
``flowkit.data.io.write_sequence``) or a directory whose sub-directories are. Labels
go to ``OUT/<sequence>/000000.npz ...`` (see ``flowkit.train.pseudolabel``).
Re-running skips finished sequences and resumes unfinished ones; labels made
with another config stop the run unless ``--overwrite``.
"""
from __future__ import annotations

import json
from pathlib import Path

NAME = "pseudolabel"
HELP = "Make scene-flow pseudo-labels for sequences with a label-free teacher (EulerFlow or NSFP), on Ray or in-process."


def add_arguments(p):
    p.add_argument("data_dir", metavar="DATA_DIR", help="a sequence directory, or a directory of them")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory of the label store")
    p.add_argument("--teacher", choices=("eulerflow", "nsfp"), default="eulerflow")
    p.add_argument("--config", default=None, metavar="JSON",
                   help='teacher config overrides, e.g. \'{"max_epochs": 20, "depth": 8}\'')
    p.add_argument("--backend", choices=("ray", "local"), default="ray",
                   help="ray: one task per sequence (default); local: in this process")
    p.add_argument("--address", default=None, help="address of an existing Ray cluster (default: start a local one)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs for the local Ray runtime (default: all)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (and Ray CPUs) per sequence (default 1)")
    p.add_argument("--overwrite", action="store_true", help="replace labels made with another config or input")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def find_sequences(data_dir) -> dict:
    from flowkit.data.io import MANIFEST

    root = Path(data_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"DATA_DIR {root} is not a directory")
    if (root / MANIFEST).exists():
        return {root.name: str(root)}
    found = {d.name: str(d) for d in sorted(root.iterdir()) if (d / MANIFEST).exists()}
    if not found:
        raise FileNotFoundError(f"no sequence directories ({MANIFEST}) in {root} or its sub-directories")
    return found


def run(args) -> int:
    try:
        config = json.loads(args.config) if args.config else None
    except json.JSONDecodeError as exc:
        raise ValueError(f"--config is not valid JSON: {exc}") from None
    if config is not None and not isinstance(config, dict):
        raise ValueError("--config must be a JSON object")
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    sequences = find_sequences(args.data_dir)
    from flowkit.train.pseudolabel import pseudolabel

    try:
        results = pseudolabel(sequences, teacher=args.teacher, teacher_config=config, out_dir=args.out,
                              address=args.address, num_cpus=args.num_cpus, backend=args.backend,
                              threads=args.threads, overwrite=args.overwrite, progress=not args.quiet)
    except TypeError as exc:  # unknown config key
        raise ValueError(f"--config: {exc}") from None
    counts = {s: sum(1 for v in results.values() if v == s) for s in ("labelled", "resumed", "skipped")}
    print(f"{len(results)} sequence(s) in {args.out}: " + ", ".join(f"{n} {s}" for s, n in counts.items()))
    return 0
