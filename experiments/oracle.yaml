# Oracle (the ceiling bound): Baseline plus perception's rule state (tl_state and the capped stop line's rho
# and orientation) as input tokens on the bus. Training targets are unchanged; it shows what a policy that
# knows the rule state achieves. Needs data with the rule fields (every redlight dataset has them).
model:
  vla:
    aux: {tl: false, sl: false}
    oracle: {enabled: true}
  loss:
    reweighting: {weighters: []}
