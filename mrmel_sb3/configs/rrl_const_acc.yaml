# Residual RL on constant acceleration (+0.1 m/s^2).
base: mrmel
method: rrl_const_acc
experts: [const_acc]
policy:
  expert_prior: null           # one expert: no gate to start
