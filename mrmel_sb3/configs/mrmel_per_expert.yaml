# MRMEL with a residual per expert: our variant (the paper has one residual for every expert); the recipe otherwise.
base: mrmel
method: mrmel_per_expert
policy:
  residual_per_expert: true
