# The weighter study (issue 13): BR weighters {DCCL+ACCL, +rule, +lateral, all four} x aux {off, on}: 8 runs.
# `rule` is the paper's proposed next step (launches under green, stops at red); `lateral` its limitation (i).
# Locally: make sweep-weighters
name: weighters
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/br.yaml, experiments/full.yaml]
  model.loss.reweighting.weighters:
    values: [[dccl, accl], [dccl, accl, rule], [dccl, accl, lateral], [dccl, accl, rule, lateral]]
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
