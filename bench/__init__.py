"""Benchmarks: ``python -m bench [--only NAME ...] [--json FILE]``; figures carry units in their keys."""
