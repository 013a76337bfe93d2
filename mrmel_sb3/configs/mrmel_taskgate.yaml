# MRMEL with a task-level gate (ours): per task and penetration, a context gate fit on the train tasks' fleet
# outcomes picks GLOSA (with the PPO residual, trained as MRTL's) or SUMO's own driver of the AV (no residual).
# The paper's MRMEL chooses per vehicle and step with the PPO actor's categorical head (configs/mrmel.yaml).
base: mrmel
method: mrmel_taskgate
experts: [glosa]
policy:
  expert_prior: null
task_gate:
  experts: [glosa, sumo]
  fit_tasks: 256
  seeds: [0]
  l2: 0.1
  hidden: 0
