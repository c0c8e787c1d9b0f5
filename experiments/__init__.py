"""One-off sweeps that chose a value once: run each from the repository root as
``python -m experiments.NAME`` (``experiments/README.md`` lists what each chose)."""
