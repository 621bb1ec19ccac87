"""Runs that chain the stages: the pipeline, the single-method experiment, local sweeps and their reports."""
