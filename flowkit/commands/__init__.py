"""Subcommands of the ``flowkit`` console script (one module each; see flowkit/cli.py)."""
