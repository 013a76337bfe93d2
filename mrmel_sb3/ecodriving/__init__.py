"""Cooperative eco-driving at signalised intersections on SUMO (libsumo): the paper's case study.

This subpackage needs the ``sumo`` extra (``pip install mrmel-sb3[sumo]``); the core plugin does not.
Importing it registers the eco-driving experts (``glosa``, ``idm``, ``idm_av``, ``sumo``) into the core
registry (:func:`mrmel_sb3.registry.register_expert`), so that pools and configs can name them.
"""

from mrmel_sb3.ecodriving import experts as experts  # registers the eco-driving experts
