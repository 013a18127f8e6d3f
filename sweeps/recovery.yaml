# The 2x2 and its bounds trained with recovery frames (experiments/*_recovery.yaml), added to the 2x2's own
# folder (name: 2x2), so that one report shows each condition with and without them, paired by seed.
# Run it after the 2x2:   make sweep-recovery   (or: redlight sweep sweeps/recovery.yaml; redlight report runs/2x2)
name: 2x2
method: grid
metric: {name: val/tl/ade@3s, goal: minimize}
parameters:
  config:
    values: [experiments/blind_recovery.yaml, experiments/baseline_recovery.yaml, experiments/br_recovery.yaml,
             experiments/aux_recovery.yaml, experiments/full_recovery.yaml, experiments/oracle_recovery.yaml]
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
