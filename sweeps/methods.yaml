# The method comparison on one dataset (the paper's Table 1): the scaled FCN-DQN, the no-scale
# ablation, the random data-collection policy, the goal programs' oracle (the upper bound) and the
# grid oracle (each program snapped to the training bins: the upper bound of a learned policy there).
#   online:  wandb sweep sweeps/methods.yaml && wandb agent <entity/project/sweep_id>
#   offline: python recipes/sweep.py --sweep=sweeps/methods.yaml --parallel=2
name: methods
description: scaled vs no-scale vs random vs oracle vs grid oracle on the same random dataset
program: recipes/experiment.py
method: grid
metric:
  name: success_rate
  goal: maximize
parameters:
  method:
    values: [scaled, noscale, random, oracle, grid_oracle]
  collect.env.backend:
    value: ideal
  collect.env.resolution:
    value: 64
  collect.size:
    value: 300
  train.steps:
    value: 1500
  train.early_stop_loss:
    value: 0.0
  eval.trials:
    value: 10
command:
  - ${env}
  - ${interpreter}
  - ${program}
  - ${args}
