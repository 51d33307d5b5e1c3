"""Experiments: grids, statistics, verdicts, reports, figures and the benches, run through the one sweep runner."""
