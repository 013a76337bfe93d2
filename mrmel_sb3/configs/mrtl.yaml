# MRTL: residual on GLOSA, context-conditioned (Jayawardana et al.).
base: mrmel
method: mrtl
experts: [glosa]
policy:
  expert_prior: null           # one expert: no gate to start
