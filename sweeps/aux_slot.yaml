# Where AUX's rule tokens sit on the causal bus: the paper's slot (after vision, ego and route, just before the
# action queries) against right after the camera tokens (model.vla.aux.slot: after_vision), three seeds, AUX.
# Each run pairs with the Baseline and AUX of the same seed in runs/2x2 (common random numbers).
#   redlight sweep sweeps/aux_slot.yaml --closed-loop 100
name: aux_slot
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/aux.yaml]
  model.vla.aux.slot:
    values: [after_vision]
  seed_everything:
    values: [0, 1, 2]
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
