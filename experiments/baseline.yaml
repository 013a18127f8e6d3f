# Baseline: no behavioral reweighting, no aux rule tokens (the base config already is this).
model:
  vla:
    aux: {tl: false, sl: false}
  loss:
    reweighting: {weighters: []}
