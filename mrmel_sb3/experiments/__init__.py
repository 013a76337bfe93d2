"""Experiments: configs, training/evaluation entry points, the paper's table and figures."""
