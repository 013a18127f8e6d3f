# A diagnostic, not a benchmark: the oracle (the rule state as input) and the Baseline trained with the decision
# frames in their training split too (world.decision_frames.in_train), to tell whether the oracle's failure on
# the decision slice is the training data's (25 red-decision frames among the 14,000 training frames) or the
# model's. Compare with the same runs of sweeps/2x2.yaml. Oversampling decision points is what BR's weights do
# by another route, so no shipped condition trains this way (docs/history.md, "The oracle on the decision slice").
#   redlight sweep sweeps/oracle_decision_train.yaml --closed-loop 100 && redlight report runs/oracle_decision_train
name: oracle_decision_train
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/oracle.yaml, experiments/baseline.yaml]
  data.init_args.world.decision_frames.in_train:
    values: [true]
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
