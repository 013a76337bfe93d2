# Multi-task RL from scratch: the residual alone (zero expert), context-conditioned.
base: mrmel
method: multitask
experts: [zero]
policy:
  expert_prior: null           # one expert: no gate to start
