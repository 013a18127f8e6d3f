# A diagnostic, not the benchmark: two of issue 20's levers together. The decoder trained on its own rollouts
# (model.vla.decoder.training: rollout; sweeps/decoder_rollout.yaml) removed the oracle's red crossings on two
# seeds of three at the main job's 600 steps; 4x the steps (sweeps/budget_4x.yaml) cut leaving the road. This
# trains the oracle, AUX, Full and Baseline with both (about 10 min a run on 2 CPU cores; `--only` picks runs).
# Each run pairs with the same condition and seed of sweeps/2x2.yaml, budget_4x and decoder_rollout.
#   redlight sweep sweeps/decoder_rollout_4x.yaml --closed-loop 100 --only 0,1
name: decoder_rollout_4x
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/oracle.yaml, experiments/aux.yaml, experiments/full.yaml, experiments/baseline.yaml]
  model.vla.decoder.training:
    values: [rollout]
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
