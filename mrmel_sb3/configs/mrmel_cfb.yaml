# MRMEL with a counterfactual baseline for the expert choice (ours): the recipe, with the gate credited by
# G_lambda - E_gate Q(s, each expert's action) at the same residual (CounterfactualGatePPO, credit "baseline").
base: mrmel
method: mrmel_cfb
ppo:
  gate_credit: baseline
