# Rule-token counts n_tl, n_sl in {1, 2, 4} (Full condition).
name: rule_tokens
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/full.yaml]
  model.vla.aux.n_tl:
    values: [1, 2, 4]
  model.vla.aux.n_sl:
    values: [1, 2, 4]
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
