# Blind (the floor bound): Baseline without the camera. Whatever the light does, this policy cannot see it;
# any rule-metric skill it shows comes from context (speed, history, route).
model:
  vla:
    vision: {enabled: false}
    aux: {tl: false, sl: false}
  loss:
    reweighting: {weighters: []}
