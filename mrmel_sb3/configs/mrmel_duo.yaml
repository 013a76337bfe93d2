# MRMEL on a pool of two strong experts (ours): GLOSA and idm_av (IDM with the AV vType's parameters, what SUMO
# does with an AV left to itself), with the recipe. The pool's other experts (human IDM, +-0.1 m/s2, zero) lose to GLOSA.
base: mrmel
method: mrmel_duo
experts: [glosa, idm_av]
policy:
  expert_prior: [0.6, 0.4]
