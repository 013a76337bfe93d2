import numpy as np

from mrmel_sb3 import FunctionExpert, make_experts
from mrmel_sb3.ecodriving.observation import ObservationLayout

layout = ObservationLayout()  # the eco-driving observation: 45 named, scaled entries

# Built-in names with keyword arguments for the expert's class (GLOSAExpert, IDMExpert, ConstantExpert).
pool = make_experts(
    ["glosa", {"name": "idm", "time_headway": 1.0, "label": "idm_1s"}, "const_acc", "const_dec", "zero"],
    layout=layout,
)


# A task expert of your own reads fields by name and recovers physical values with layout.raw.
def cruise(obs: np.ndarray) -> np.ndarray:
    v = layout.raw(obs, "speed")  # m/s
    v_lim = layout.raw(obs, "speed_limit")  # m/s
    return np.clip((v_lim - v) / 2.0, -3.0, 3.0).astype(np.float32)[:, None]  # m/s², shape (n, 1)


pool.append(FunctionExpert("cruise", cruise, observation_check=layout.check_space))

obs = np.zeros((4, layout.size), dtype=np.float32)  # a batch of 4 (normalised) observations
print({expert.name: np.asarray(expert.act(obs)).shape for expert in pool})
# {'glosa': (4, 1), 'idm_1s': (4, 1), 'const_acc': (4, 1), 'const_dec': (4, 1), 'zero': (4, 1), 'cruise': (4, 1)}
