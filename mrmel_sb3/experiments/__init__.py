"""Experiments: configs, training and evaluation of a config, the paper's table and figures.

One idea per module: :mod:`~mrmel_sb3.experiments.config` (the YAML configs),
:mod:`~mrmel_sb3.experiments.factory` (env stack and model of a config), :mod:`~mrmel_sb3.experiments.train`
(train a config, resume from checkpoints), :mod:`~mrmel_sb3.experiments.evaluate` (evaluate a run or a
controller) over the protocol of :mod:`~mrmel_sb3.experiments.evaluation`, :mod:`~mrmel_sb3.experiments.compare`
(the table), :mod:`~mrmel_sb3.experiments.plots` (the figures), :mod:`~mrmel_sb3.experiments.reproduce`
(the one-command reproduction and the quick start), :mod:`~mrmel_sb3.experiments.runs` (run folders on disk)
and :mod:`~mrmel_sb3.experiments.cli` (the ``mrmel-sb3`` command line, the only place that parses arguments).
"""
