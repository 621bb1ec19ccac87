# The method comparison on the physical backend (SAPIEN Panda + Newton towel), sized for a 2-core
# CPU: the 300-fold random dataset at 64 px (data/random_sapien_64px: recipes/collect.py
# --env.backend=sapien --env.resolution=64 --out=data/random_sapien_64px, ~41 min), 1000 training steps per learned method, and
# 3 trials of up to 4 folds per paper goal (the paper: 200 px, ~20k steps, 10 trials).
#   python recipes/sweep.py --sweep=sweeps/methods_sapien.yaml --parallel=2
#   python recipes/report_sweep.py --results=runs/sweeps/methods_sapien/results.jsonl --paper=true
name: methods_sapien
description: scaled vs no-scale vs random vs oracle vs grid oracle on the SAPIEN+cloth backend (reduced for a 2-core CPU)
program: recipes/experiment.py
method: grid
metric:
  name: success_rate
  goal: maximize
parameters:
  method:
    values: [scaled, noscale, random, oracle, grid_oracle]
  collect.env.backend:
    value: sapien
  collect.env.resolution:
    value: 64
  collect.size:
    value: 300
  collect.out:
    value: data/random_sapien_64px
  train.steps:
    value: 1000
  train.early_stop_loss:
    value: 0.0
  eval.trials:
    value: 3
  eval.max_folds:
    value: 4
  eval.goals:
    value: "small_inward,double_inward,four_corners_inward,triangle,double_straight,double_triangle"
command:
  - ${env}
  - ${interpreter}
  - ${program}
  - ${args}
