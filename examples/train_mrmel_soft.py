"""MRMEL with soft gating: the policy blends the five experts with softmax weights instead of picking one.

The nominal actions of every expert are appended to the observation and the Gaussian is centred on
``sum_k w_k * nominal_k + residual`` (see the README, "Hard or soft gating"). Usage::

    python examples/train_mrmel_soft.py               # ~2 minutes on 2 cores, small network
    python examples/train_mrmel_soft.py --paper --timesteps 2000000 --horizon 1000
"""

from __future__ import annotations

from collections.abc import Sequence

from ecodriving_common import Result, run_training_example

from mrmel_sb3 import MRMELVecEnv
from mrmel_sb3.ecodriving.experts import paper_expert_pool
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv


def make_env(raw: EcoDrivingVecEnv) -> MRMELVecEnv:
    """The paper's pool of five experts, soft gating (a gated mixture of their actions)."""
    return MRMELVecEnv(raw, paper_expert_pool(raw.layout), gating="soft", active_key=raw.layout.index("active"))


def main(argv: Sequence[str] | None = None) -> Result:
    """Train soft-gated MRMEL, evaluate it on held-out scenarios, print the result.

    :param argv: command-line arguments (``None``: ``sys.argv[1:]``); see ``--help``
    """
    return run_training_example("mrmel_soft", __doc__, make_env, argv)


if __name__ == "__main__":
    main()
