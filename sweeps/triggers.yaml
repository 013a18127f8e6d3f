# Trigger-threshold variants around the paper's -1.5 / -3.0 / +2.5 m/s² (Full condition).
name: triggers
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/full.yaml]
  model.loss.reweighting.dccl.sustained_accel:
    values: [-1.0, -1.5, -2.0]
  model.loss.reweighting.dccl.hard_brake_accel:
    values: [-2.5, -3.0, -3.5]
  model.loss.reweighting.accl.hard_accel:
    values: [2.0, 2.5, 3.0]
  seed_everything:
    values: [0]
command:
  - ${env}
  - redlight
  - fit
  - --config
  - experiments/base.yaml
  - --config
  - experiments/model/tiny.yaml
  - --config
  - experiments/sweep_cpu.yaml
  - ${args}
