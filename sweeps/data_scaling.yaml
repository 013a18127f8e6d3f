# Data scaling: Full at train_fraction 0.25, 0.5, 0.75, 1.0 (nested subsets) plus Baseline at 1.0.
# A grid has no "plus", so each point is one small condition file under experiments/scaling/.
name: data_scaling
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/scaling/full_f025.yaml, experiments/scaling/full_f050.yaml,
             experiments/scaling/full_f075.yaml, experiments/scaling/full_f100.yaml,
             experiments/scaling/baseline_f100.yaml]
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
