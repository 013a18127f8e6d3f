# Blind trained with recovery frames (WorldConfig.recovery; redlight/data/synthetic/recovery.py): half the
# training frames start from a pose perturbed by U[-1, 1] m, U[-5, 5] deg and U[-10, 10] % of the speed, seen
# from there and labelled with the expert's plan back to the lane centre. Val and test are the default world's
# frames (the same bytes), so every metric compares with the condition trained without them.
# The condition itself is experiments/blind.yaml:
#  Blind (the floor bound): Baseline without the camera. Whatever the light does, this policy cannot see it;
#  any rule-metric skill it shows comes from context (speed, history, route).
model:
  vla:
    vision: {enabled: false}
    aux: {tl: false, sl: false}
  loss:
    reweighting: {weighters: []}
data:
  init_args:
    world:
      recovery: {share: 0.5}
