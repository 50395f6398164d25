"""Simulation, datasets, metrics, the comparison harness, plots and the command line."""
