"""RRL(IDM) (residual RL): a learned residual on top of the intelligent driver model.

Usage::

    python examples/train_rrl_idm.py                  # ~2 minutes on 2 cores, small network
    python examples/train_rrl_idm.py --paper --timesteps 2000000 --horizon 1000
"""

from __future__ import annotations

from collections.abc import Sequence

from ecodriving_common import Result, run_training_example

from mrmel_sb3 import MRMELVecEnv
from mrmel_sb3.ecodriving.experts import IDMExpert
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv


def make_env(raw: EcoDrivingVecEnv) -> MRMELVecEnv:
    """IDM alone as the nominal policy."""
    return MRMELVecEnv(raw, [IDMExpert(raw.layout)], active_key=raw.layout.index("active"))


def main(argv: Sequence[str] | None = None) -> Result:
    """Train RRL(IDM), evaluate it on held-out scenarios against all human drivers, print the result.

    :param argv: command-line arguments (``None``: ``sys.argv[1:]``); see ``--help``
    """
    return run_training_example("rrl_idm", __doc__, make_env, argv)


if __name__ == "__main__":
    main()
