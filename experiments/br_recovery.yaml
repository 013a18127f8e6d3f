# BR trained with recovery frames (WorldConfig.recovery; redlight/data/synthetic/recovery.py): half the
# training frames start from a pose perturbed by U[-1, 1] m, U[-5, 5] deg and U[-10, 10] % of the speed, seen
# from there and labelled with the expert's plan back to the lane centre. Val and test are the default world's
# frames (the same bytes), so every metric compares with the condition trained without them.
# The condition itself is experiments/br.yaml:
#  BR: behavioral reweighting with both weighters (DCCL x ACCL, clipped to [1, w_max]); no aux.
model:
  vla:
    aux: {tl: false, sl: false}
  loss:
    reweighting: {weighters: [dccl, accl], w_max: 15.0}
data:
  init_args:
    world:
      recovery: {share: 0.5}
