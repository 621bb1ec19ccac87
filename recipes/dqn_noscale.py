"""The "no scale" ablation end to end: per rotation the network outputs one heatmap per distance
(no image scaling); same dataset, training and protocol as recipes/dqn_scaled.py.

    python recipes/dqn_noscale.py --preset=cpu
"""

from foldrl.experiments.pipeline import pipeline_main

if __name__ == "__main__":
    raise SystemExit(pipeline_main(method="noscale"))
