# Reweighting {off, DCCL, ACCL, DCCL+ACCL} x aux {off, TL, SL, both}: 16 runs.
name: toggles_4x4
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  model.loss.reweighting.weighters:
    values: [[], [dccl], [accl], [dccl, accl]]
  model.vla.aux.tl:
    values: [false, true]
  model.vla.aux.sl:
    values: [false, true]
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
