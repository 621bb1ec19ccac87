"""Runs that chain the stages: the experiment runner, local sweeps and their reports."""
