# Base config: the Baseline condition (no BR, no aux) on the embedded synthetic world, tiny model.
# Compose left to right: redlight fit --config experiments/base.yaml --config experiments/full.yaml
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_steps: 200
  val_check_interval: 100
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 10
  gradient_clip_val: 1.0
  precision: 32-true
  # The datamodule builds its own seeded DistributedSampler (exact resume); Lightning must not replace it.
  use_distributed_sampler: false
  default_root_dir: runs/default
  enable_progress_bar: true
  logger:
    class_path: redlight.loggers.RedLightWandbLogger
    init_args:
      project: redlight
      save_dir: runs/default
  callbacks:
    - class_path: redlight.callbacks.RunCheckpoint
      init_args:
        monitor: val/tl/ade@3s
        mode: min
        filename: best
        save_last: true
        save_top_k: 1
    # An exponential moving average of the weights (time constant about 100 steps): validation and the
    # checkpoints hold the average (the trained weights ride along as `current_model_state`), so `test` on
    # last.ckpt evaluates the average at the last step; `--model.eval_weights raw` evaluates the trained ones.
    - class_path: lightning.pytorch.callbacks.EMAWeightAveraging
      init_args:
        decay: 0.99
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    # W&B tables (buckets, rules) and BEV overlay images at each validation; inert without W&B.
    - class_path: redlight.callbacks.WandbDashboard
    # `redlight predict` writes <default_root_dir>/predictions.npz (read by `redlight evaluate`).
    - class_path: redlight.callbacks.PredictionWriter
    # The step and stage a sweep's progress display shows; inert outside `redlight sweep`.
    - class_path: redlight.callbacks.ProgressFile
model:
  vla:
    aux:
      tl: false
      sl: false
  loss:
    reweighting:
      weighters: []
data:
  class_path: redlight.data.datamodule.SyntheticDataModule
  init_args:
    cache_dir: data/synthetic
    batch_size: 32
    num_workers: 1
    val_max_frames: 4000
