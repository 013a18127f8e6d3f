# Sweep settings for the tiny CPU model (used by every sweeps/*.yaml): 600 steps at batch 32 (about 2 min
# on 2 cores), validation on the first 4,000 val frames every 200 steps; test always uses the whole split.
trainer:
  max_steps: 600
  val_check_interval: 200
  enable_progress_bar: false
data:
  init_args:
    num_workers: 1
    val_max_frames: 4000
