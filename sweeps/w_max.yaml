# Full at several clip values w_max (paper default 15).
name: w_max
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/full.yaml]
  model.loss.reweighting.w_max:
    values: [1.0, 3.0, 5.0, 10.0, 15.0, 25.0]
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
