# Single toggle: reweighting by the acceleration weighter only.
model:
  loss:
    reweighting: {weighters: [accl]}
