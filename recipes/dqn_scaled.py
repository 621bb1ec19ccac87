"""The paper's method end to end: collect random folds (or resume), train the scaled FCN-DQN offline
(or resume), evaluate it (training grid and 16x5 test grid) with the random and oracle baselines,
and write the results table and pictures.

    python recipes/dqn_scaled.py                    # analytic env at 200 px, 300 folds, 20k steps (paper settings)
    python recipes/dqn_scaled.py --preset=cpu       # 64 px, 1500 steps per method (~20 min on a 2-core CPU)
    python recipes/dqn_scaled.py --preset=tiny      # a smoke run
    python recipes/dqn_scaled.py --help             # every setting (--collect.*, --train.*, --eval.*)
"""

from foldrl.experiments.pipeline import pipeline_main

if __name__ == "__main__":
    raise SystemExit(pipeline_main(method="scaled"))
