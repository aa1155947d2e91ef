"""Experiments: TOML settings, the experiment, sweeps and their store, tuning, claims,
the report and the reproduction of the paper.  The top layer below the command line."""
