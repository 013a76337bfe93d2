"""Cooperative eco-driving at signalised intersections on SUMO (libsumo): the paper's case study.

This subpackage needs the ``sumo`` extra (``pip install mrmel-sb3[sumo]``); the core plugin does not.
Importing it registers the eco-driving experts (``glosa``, ``idm``, ``idm_av``, ``sumo``) into the core
registry (:func:`mrmel_sb3.registry.register_expert`), so that pools and configs can name them, and the
env ``mrmel_sb3/EcoDriving-v0`` into Gymnasium's registry (``gymnasium.make_vec``, see
:mod:`~mrmel_sb3.ecodriving.registration`). The PettingZoo view of one simulation is
:class:`mrmel_sb3.ecodriving.parallel_env.EcoDrivingParallelEnv` (the ``pettingzoo`` extra).
"""

import gymnasium as _gym

from mrmel_sb3.ecodriving import experts as experts  # registers the eco-driving experts

# by name: the factory's module (and SUMO's) loads only when the env is made
if "mrmel_sb3/EcoDriving-v0" not in _gym.registry:
    _gym.register(id="mrmel_sb3/EcoDriving-v0", vector_entry_point="mrmel_sb3.ecodriving.registration:make_vec_env")
