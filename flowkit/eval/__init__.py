"""Scoring and looking: ``metrics`` (the AV2 scene-flow metrics), ``evaluation`` (methods over
pairs), ``methods`` (the one registry of named methods), ``baselines``, ``real_checks`` (label-free
checks on real sweeps), ``viz`` (pictures) and ``rerun_log`` (recordings for the rerun viewer)."""
