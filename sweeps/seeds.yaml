# Seeds: the training randomness (init, batches, relabelling, augmentation) of both learned methods
# on one dataset; add eval.seed or collect.seed to include the trials' or the dataset's variance.
#   online:  wandb sweep sweeps/seeds.yaml && wandb agent <entity/project/sweep_id>
#   offline: python recipes/sweep.py sweeps/seeds.yaml --parallel=2
name: seeds
description: scaled and no-scale over training seeds
program: recipes/experiment.py
method: grid
metric:
  name: success_rate
  goal: maximize
parameters:
  method:
    values: [scaled, noscale]
  train.seed:
    values: [0, 1, 2]
  collect.env.backend:
    value: ideal
  collect.env.resolution:
    value: 64
  train.steps:
    value: 1500
  train.early_stop_loss:
    value: 0.0
command:
  - ${env}
  - ${interpreter}
  - ${program}
  - ${args}
