# MRMEL with a sixth expert (ours): the pool of five plus idm_av, IDM with the AV vType's parameters (what SUMO does
# with an AV left to itself), and the recipe. AVs left to SUMO beat GLOSA on 19 of the 64 validation task-penetrations.
base: mrmel
method: mrmel_avidm
experts: [glosa, idm, const_acc, const_dec, zero, idm_av]
policy:
  expert_prior: [0.5, 0.1, 0.1, 0.1, 0.1, 0.1]   # gate starts on GLOSA, as the recipe, the sixth expert at the others' share
