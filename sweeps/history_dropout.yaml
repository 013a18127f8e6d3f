# A diagnostic, not the benchmark: past-motion dropout (ChauffeurNet) at the main job's budget. With
# model.vla.context.history_dropout: 0.5 half the training samples plan without their ego-history tokens, so a
# stop's onset cannot be read off the braking already in the history (the copycat shortcut that lets a policy
# score well in open loop and never start braking in closed loop). Each run pairs with the same condition and
# seed of sweeps/2x2.yaml (common random numbers: the same data, and the same initial weights for every module
# the two share).
#   redlight sweep sweeps/history_dropout.yaml --seeds 0,1,2 --closed-loop 100  (with --only 0,1,...,11: the
#   oracle, AUX, Baseline and Full, the runs in docs/results.md)
name: history_dropout
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/oracle.yaml, experiments/aux.yaml, experiments/baseline.yaml, experiments/full.yaml,
             experiments/blind.yaml, experiments/br.yaml]
  model.vla.context.history_dropout:
    values: [0.5]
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
