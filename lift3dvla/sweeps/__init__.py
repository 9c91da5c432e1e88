"""Optuna sweeps that reproduce the paper's ablations: sweep files, the runner and the report."""

from lift3dvla.sweeps.spec import Point, Sweep, SweepError, load_sweep

__all__ = ["Point", "Sweep", "SweepError", "load_sweep"]
