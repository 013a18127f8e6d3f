# CSV logging instead of W&B: compose after base.yaml. (Sweeps set W&B fields on the logger; use W&B there.)
trainer:
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/default
      name: csv
