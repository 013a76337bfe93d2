# Residual RL on IDM.
base: mrmel
method: rrl_idm
experts: [idm]
policy:
  expert_prior: null           # one expert: no gate to start
