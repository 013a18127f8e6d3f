# Aux-loss coefficients (Full condition): the presence and the gated terms scaled together per task.
name: aux_lambda
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/full.yaml]
  model.loss.aux.tl_color:
    values: [0.25, 1.0, 4.0]
  model.loss.aux.sl_distance:
    values: [0.25, 1.0, 4.0]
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
