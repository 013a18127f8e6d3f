# Full trained with recovery frames (WorldConfig.recovery; redlight/data/synthetic/recovery.py): half the
# training frames start from a pose perturbed by U[-1, 1] m, U[-5, 5] deg and U[-10, 10] % of the speed, seen
# from there and labelled with the expert's plan back to the lane centre. Val and test are the default world's
# frames (the same bytes), so every metric compares with the condition trained without them.
# The condition itself is experiments/full.yaml:
#  Full: BR and AUX together (the paper's RedLight-VLA).
model:
  vla:
    aux: {tl: true, sl: true, n_tl: 1, n_sl: 2}
  loss:
    reweighting: {weighters: [dccl, accl], w_max: 15.0}
data:
  init_args:
    world:
      recovery: {share: 0.5}
