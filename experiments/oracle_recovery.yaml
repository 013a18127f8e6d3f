# Oracle trained with recovery frames (WorldConfig.recovery; redlight/data/synthetic/recovery.py): half the
# training frames start from a pose perturbed by U[-1, 1] m, U[-5, 5] deg and U[-10, 10] % of the speed, seen
# from there and labelled with the expert's plan back to the lane centre. Val and test are the default world's
# frames (the same bytes), so every metric compares with the condition trained without them.
# The condition itself is experiments/oracle.yaml:
#  Oracle (the ceiling bound): Baseline plus perception's rule state (tl_state and the capped stop line's rho
#  and orientation) as input tokens on the bus. Training targets are unchanged; it shows what a policy that
#  knows the rule state achieves. Needs data with the rule fields (every redlight dataset has them).
model:
  vla:
    aux: {tl: false, sl: false}
    oracle: {enabled: true}
  loss:
    reweighting: {weighters: []}
data:
  init_args:
    world:
      recovery: {share: 0.5}
