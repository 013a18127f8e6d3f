# Single toggle: reweighting by the deceleration weighter only. Compose with aux_tl/aux_sl for the 4x4.
model:
  loss:
    reweighting: {weighters: [dccl]}
