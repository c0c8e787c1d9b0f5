"""The product benchmarks: run each from the repository root as ``python -m bench.NAME``
(``bench/README.md`` lists them and their targets)."""
