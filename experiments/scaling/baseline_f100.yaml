# Data scaling: the full-data Baseline that every Full point is compared with.
model:
  vla:
    aux: {tl: false, sl: false}
  loss:
    reweighting: {weighters: []}
data:
  init_args:
    train_fraction: 1.0
