"""RRL(-0.1): a learned residual on top of a constant deceleration of -0.1 m/s² (the paper's baseline).

Usage::

    python examples/train_rrl_const_dec.py            # ~2 minutes on 2 cores, small network
    python examples/train_rrl_const_dec.py --paper --timesteps 2000000 --horizon 1000
"""

from __future__ import annotations

from collections.abc import Sequence

from ecodriving_common import Result, run_training_example

from mrmel_sb3 import ConstantExpert, MRMELVecEnv
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv


def make_env(raw: EcoDrivingVecEnv) -> MRMELVecEnv:
    """The constant -0.1 m/s² expert alone (give the magnitude)."""
    return MRMELVecEnv(raw, [ConstantExpert.deceleration(0.1)], active_key=raw.layout.index("active"))


def main(argv: Sequence[str] | None = None) -> Result:
    """Train RRL(-0.1), evaluate it on held-out scenarios against all human drivers, print the result.

    :param argv: command-line arguments (``None``: ``sys.argv[1:]``); see ``--help``
    """
    return run_training_example("rrl_const_dec", __doc__, make_env, argv)


if __name__ == "__main__":
    main()
