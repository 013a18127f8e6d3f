# A diagnostic, not the benchmark: past-motion dropout (sweeps/history_dropout.yaml) at 4x the main job's
# steps (sweeps/budget_4x.yaml), the budget that cut leaving the road most. The oracle, AUX, Full and
# Baseline, about 9 min a run on 2 CPU cores (`--only` picks runs). Each run pairs with the same
# condition and seed of budget_4x (common random numbers).
#   redlight sweep sweeps/history_dropout_4x.yaml --closed-loop 100 --only 0,1
name: history_dropout_4x
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/oracle.yaml, experiments/aux.yaml, experiments/full.yaml, experiments/baseline.yaml]
  model.vla.context.history_dropout:
    values: [0.5]
  trainer.max_steps:
    values: [2400]
  trainer.val_check_interval:
    values: [400]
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
