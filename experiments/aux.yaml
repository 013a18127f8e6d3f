# AUX: auxiliary rule tokens (TL and SL) with their heads; no reweighting.
model:
  vla:
    aux: {tl: true, sl: true, n_tl: 1, n_sl: 2}
  loss:
    reweighting: {weighters: []}
