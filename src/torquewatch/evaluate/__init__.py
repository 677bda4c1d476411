"""Evaluation: synthetic and simulated scenarios, metrics, plots and reports (plots import matplotlib lazily)."""
