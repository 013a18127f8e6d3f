# BR: behavioral reweighting with both weighters (DCCL x ACCL, clipped to [1, w_max]); no aux.
model:
  vla:
    aux: {tl: false, sl: false}
  loss:
    reweighting: {weighters: [dccl, accl], w_max: 15.0}
