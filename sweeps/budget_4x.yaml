# A diagnostic, not a benchmark: Baseline, AUX, Full and the oracle at 4x the sweep's training budget (2,400
# steps, validation every 400; the same schedule shape), seed 0, to tell whether what keeps issue 20's closed-loop
# acceptance out of reach at 600 steps (leaving the road; the ceiling's red violations) is the budget's.
# Compare with the same conditions and seed of sweeps/2x2.yaml (docs/history.md, "World v5, scoring 1: four times the budget").
#   redlight sweep sweeps/budget_4x.yaml --closed-loop 100 --dagger 2
name: budget_4x
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/baseline.yaml, experiments/aux.yaml, experiments/full.yaml, experiments/oracle.yaml]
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
