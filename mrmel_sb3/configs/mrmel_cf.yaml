# MRMEL with the counterfactual credit of the expert choice (ours): the recipe, with the gate credited by
# Q(s, chosen expert's action) - E_gate Q(s, each expert's action) at the same residual (CounterfactualGatePPO).
base: mrmel
method: mrmel_cf
ppo:
  gate_credit: counterfactual
