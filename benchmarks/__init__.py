"""Benchmarks of MAC: the loops and figures that `mac bench` and `mac bench-env` print."""
