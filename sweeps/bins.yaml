# Bin resolutions of the scaled method: rotations 4/8/16 and 1/3/5 scales at training time (each
# grid its own random dataset, collected in its bins as in the paper), evaluated on the training
# grid (test_grid.rotations 0) and on the paper's test-time grid of 16 rotations x 5 scales.
#   online:  wandb sweep sweeps/bins.yaml && wandb agent <entity/project/sweep_id>
#   offline: python recipes/sweep.py sweeps/bins.yaml --parallel=2
name: bins
description: train-time x test-time action-grid resolution of the scaled method
program: recipes/experiment.py
method: grid
metric:
  name: success_rate
  goal: maximize
parameters:
  method:
    value: scaled
  collect.grid.rotations:
    values: [4, 8, 16]
  collect.grid.scales:
    values: ["1", "2,1,0.5", "2,1.5,1,0.667,0.5"]
  test_grid.rotations:
    values: [0, 16]
  test_grid.scales:
    value: "2,1.5,1,0.667,0.5"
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
