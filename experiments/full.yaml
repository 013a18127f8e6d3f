# Full: BR and AUX together (the paper's RedLight-VLA).
model:
  vla:
    aux: {tl: true, sl: true, n_tl: 1, n_sl: 2}
  loss:
    reweighting: {weighters: [dccl, accl], w_max: 15.0}
