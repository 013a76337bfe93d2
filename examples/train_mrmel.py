"""MRMEL (the paper): one PPO policy picks one of five experts per step and adds a learned residual.

The pool, in the paper's order: GLOSA, IDM, constant +0.1 m/s², constant -0.1 m/s², zero.
Usage::

    python examples/train_mrmel.py                    # ~2 minutes on 2 cores, small network
    python examples/train_mrmel.py --paper --timesteps 2000000 --horizon 1000 --n-train 64 --n-test 8
    tensorboard --logdir runs/examples/tb             # mrmel/expert_share/<name> (the paper's Figure 4)
"""

from __future__ import annotations

from collections.abc import Sequence

from ecodriving_common import Result, run_training_example

from mrmel_sb3 import MRMELVecEnv
from mrmel_sb3.ecodriving.experts import paper_expert_pool
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv


def make_env(raw: EcoDrivingVecEnv) -> MRMELVecEnv:
    """The paper's pool of five experts, hard gating (one expert per step)."""
    return MRMELVecEnv(raw, paper_expert_pool(raw.layout), active_key=raw.layout.index("active"))


def main(argv: Sequence[str] | None = None) -> Result:
    """Train MRMEL, evaluate it on held-out scenarios against all human drivers, print the result.

    :param argv: command-line arguments (``None``: ``sys.argv[1:]``); see ``--help``
    """
    return run_training_example("mrmel", __doc__, make_env, argv)


if __name__ == "__main__":
    main()
