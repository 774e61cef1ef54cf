"""Test support for the reliability suite (benchmarks/reliability.py, tests/reliability/):
the decoders' fuzz harness, the REST checks and the simulated service as a child process."""
