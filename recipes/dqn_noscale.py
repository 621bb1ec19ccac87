"""The "no scale" ablation end to end: per rotation the network outputs one heatmap per distance
(no image scaling); same dataset, training and protocol as recipes/dqn_scaled.py, with the scaled
method trained beside it. It is ``recipes/experiment.py --method=noscale`` with the comparison's defaults.

    python recipes/dqn_noscale.py --preset=cpu
"""

from foldrl.experiments.experiment import experiment_main
from foldrl.settings import COMPARISON

if __name__ == "__main__":
    raise SystemExit(experiment_main(prog="recipes/dqn_noscale.py", defaults={"method": "noscale", **COMPARISON}))
