# Single toggle: the traffic-light rule token and head only.
model:
  vla:
    aux: {tl: true, sl: false}
