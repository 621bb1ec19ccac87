"""The paper's method end to end: collect random folds (or resume), train the scaled FCN-DQN offline
(or resume) and the no-scale ablation on the same data, evaluate both (the scaled net also on the
16x5 test grid) beside the random, oracle and grid-oracle baselines, and write the table and pictures.
It is ``recipes/experiment.py --method=scaled`` with the comparison's defaults
(``foldrl.settings.COMPARISON``: ``--fine_grid=true --ablation=true --eval.baselines=random,oracle,grid_oracle``).

    python recipes/dqn_scaled.py                    # analytic env at 200 px, 300 folds, 20k steps (paper settings)
    python recipes/dqn_scaled.py --preset=cpu       # 64 px, 1500 steps per method (~20 min on a 2-core CPU)
    python recipes/dqn_scaled.py --preset=tiny      # a smoke run
    python recipes/dqn_scaled.py --help             # every setting (--collect.*, --train.*, --eval.*)
"""

from foldrl.experiments.experiment import experiment_main
from foldrl.settings import COMPARISON

if __name__ == "__main__":
    raise SystemExit(experiment_main(prog="recipes/dqn_scaled.py", defaults={"method": "scaled", **COMPARISON}))
