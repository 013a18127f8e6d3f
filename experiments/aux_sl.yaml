# Single toggle: the stop-line rule tokens and head only.
model:
  vla:
    aux: {tl: false, sl: true}
