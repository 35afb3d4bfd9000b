"""Experiments, aggregation, plots and videos."""
