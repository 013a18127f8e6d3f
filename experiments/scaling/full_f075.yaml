# Data scaling: Full (BR + AUX) on a nested 0.75 share of the training sequences.
model:
  vla:
    aux: {tl: true, sl: true, n_tl: 1, n_sl: 2}
  loss:
    reweighting: {weighters: [dccl, accl], w_max: 15.0}
data:
  init_args:
    train_fraction: 0.75
