# Sweep settings for the tiny CPU model (used by every sweeps/*.yaml): 600 steps at batch 32 (about 2 min
# on 2 cores), validation on the first 4,000 val frames every 200 steps; test always uses the whole split.
# The counterfactual probe runs at test only: checkpoints are chosen on val/tl/ade@3s, which it does not touch.
# Batches load in the training process (num_workers 0): on 2 cores a loader worker competes with torch's two
# threads, and a fit of 120 steps took 46.3 s with one worker against 35.4 s without, to the same weights bit
# for bit (the batches are a function of the step, not of the loader's processes; docs/benchmarks.md).
# Validation and test run in batches of 256: the same numbers up to float rounding (each metric is a per-frame
# column), 0-10% faster per rollout than 32 here (docs/benchmarks.md).
trainer:
  max_steps: 600
  val_check_interval: 200
  enable_progress_bar: false
data:
  init_args:
    num_workers: 0
    val_max_frames: 4000
    eval_batch_size: 256
model:
  probe_at_validation: false
