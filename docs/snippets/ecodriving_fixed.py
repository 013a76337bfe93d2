from mrmel_sb3.ecodriving.rollout import run_controller
from mrmel_sb3.ecodriving.scenarios import ScenarioSet

task = ScenarioSet.from_intersectionzoo("salt-lake-city").split_by_intersection()["test"][0]
human = run_controller(task, "idm", seed=0, horizon=200.0, penetration=0.0)  # all-human baseline
glosa = run_controller(task, "glosa", seed=0, horizon=200.0, penetration=1.0)  # every AV on GLOSA
sumo = run_controller(task, None, seed=0, horizon=200.0, penetration=1.0)  # AVs left to SUMO
for name, m in [("human", human), ("glosa", glosa), ("sumo", sumo)]:
    print(f"{name}: {m.co2_per_vehicle:.1f} g CO2/veh, throughput {m.throughput}")
