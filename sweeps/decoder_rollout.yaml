# A diagnostic, not the benchmark: the 2x2 and its bounds with the decoder trained on its own rollouts
# (model.vla.decoder.training: rollout) instead of the expert's previous chunks (teacher forcing, the default).
# Given the expert's chunks the trained decoders plan over a red line the expert stops at on 0-31% of the
# braking frames; rolled out on their own, on 4-74% (docs/history.md, "World v5, scoring 1: four times the budget").
# Each run pairs with the same condition and seed of sweeps/2x2.yaml (common random numbers).
#   redlight sweep sweeps/decoder_rollout.yaml --closed-loop 100
name: decoder_rollout
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/oracle.yaml, experiments/baseline.yaml, experiments/aux.yaml, experiments/full.yaml,
             experiments/blind.yaml, experiments/br.yaml]
  model.vla.decoder.training:
    values: [rollout]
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
