# MRMEL with the paper's hyperparameters on this task: lr 1e-4, gamma 0.99, the reward weights, a uniform gate at start.
base: base
method: mrmel_paper
