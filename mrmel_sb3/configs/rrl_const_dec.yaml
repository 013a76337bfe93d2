# Residual RL on constant deceleration (-0.1 m/s^2).
base: mrmel
method: rrl_const_dec
experts: [const_dec]
policy:
  expert_prior: null           # one expert: no gate to start
