# Decoder training study (how the default of model.vla.decoder.training and .output was chosen): what the
# motion tokens see in training x how outputs become motion, on Baseline and AUX. Results: README,
# "Decoder training". Locally: make sweep-decoder
name: decoder
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/baseline.yaml, experiments/aux.yaml]
  model.vla.decoder.output:
    values: [delta, kinematic]
  model.vla.decoder.training:
    values: [teacher_forcing, noisy_teacher, rollout, context_only]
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
