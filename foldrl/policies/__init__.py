"""Policies: modules that read fold-env observations and write the physical fold ``action``."""

from foldrl.policies.greedy import GreedyFoldPolicy
from foldrl.policies.random_fold import RandomFoldPolicy

__all__ = ["GreedyFoldPolicy", "RandomFoldPolicy"]
