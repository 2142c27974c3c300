"""``python -m flowkit.train.distill``: the pipeline's command line (the options of ``flowkit distill``)."""
import sys

from flowkit.train.distill.cli import main

if __name__ == "__main__":
    sys.exit(main())
