# The paper's 2x2 (Baseline, BR, AUX, Full) between its floor (blind: no camera) and ceiling (oracle: the rule
# state as input), on the tiny CPU model and the embedded synthetic world.
# Locally:   redlight sweep sweeps/2x2.yaml        (or: make sweep-2x2)
# With W&B:  wandb sweep sweeps/2x2.yaml && wandb agent <entity/project/sweep-id>
name: 2x2
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/blind.yaml, experiments/baseline.yaml, experiments/br.yaml, experiments/aux.yaml,
             experiments/full.yaml, experiments/oracle.yaml]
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
