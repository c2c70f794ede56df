"""Benchmark programs of jsmplx (run as `python -m benchmarks`)."""
