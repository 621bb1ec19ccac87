"""foldrl: offline goal-conditioned RL for fabric folding (Lee et al., CoRL 2020), on TorchRL.

Sees the worlds only through the fold-env interface of :mod:`envs`.
"""

__version__ = "0.1.0"
