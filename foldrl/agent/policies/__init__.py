"""Policies: modules that read fold-env observations and write the physical fold ``action``."""

from foldrl.agent.policies.greedy import GreedyFoldPolicy
from foldrl.agent.policies.random_fold import RandomFoldPolicy

__all__ = ["GreedyFoldPolicy", "RandomFoldPolicy"]
