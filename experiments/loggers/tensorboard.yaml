# TensorBoard logging instead of W&B (needs the `tensorboard` package, in the dev extra). Compose after base.yaml.
trainer:
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs/default
      name: tensorboard
