"""Cooperative eco-driving at signalised intersections on SUMO (libsumo): the paper's case study.

This subpackage needs the ``sumo`` extra (``pip install mrmel-sb3[sumo]``); the core plugin does not.
"""
