"""Simulation: benchmark scenarios and the lockstep batch simulator of the pure core."""
