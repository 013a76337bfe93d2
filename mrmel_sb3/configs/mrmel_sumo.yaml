# MRMEL on GLOSA and SUMO's own driver of the AV (ours): choosing 'sumo' hands the AV's step over to SUMO (no command,
# no residual), as the table's 'AVs left to SUMO' row drives; the pair's per-task oracle is 1.6 / 3.4 points above GLOSA.
base: mrmel
method: mrmel_sumo
experts: [glosa, sumo]
policy:
  expert_prior: [0.6, 0.4]
