"""Benchmarks (run from the repository root: `python -m bench.<name>`) and the server harness
that tests and benchmarks share (bench/harness.py)."""
