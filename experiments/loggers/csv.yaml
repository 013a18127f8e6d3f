# CSV logging instead of W&B: compose after base.yaml (single runs and sweeps alike).
trainer:
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/default
      name: csv
