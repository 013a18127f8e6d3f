# A diagnostic, not a benchmark: the oracle (the rule state as input) at 4x the sweep's training budget (2,400
# steps), on the default data and with the decision frames in training too, to tell whether the ceiling's failure
# on the decision slice is the budget's. Compare with the oracle of sweeps/2x2.yaml (600 steps) and of
# sweeps/oracle_decision_train.yaml (docs/history.md, "The oracle on the decision slice").
#   redlight sweep sweeps/oracle_budget.yaml --closed-loop 100
name: oracle_budget
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/oracle.yaml]
  trainer.max_steps:
    values: [2400]
  trainer.val_check_interval:
    values: [400]
  data.init_args.world.decision_frames.in_train:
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
