"""MRTL (multi-residual task learning): a learned residual on top of GLOSA, the single expert.

Usage::

    python examples/train_mrtl.py                     # ~2 minutes on 2 cores, small network
    python examples/train_mrtl.py --paper --timesteps 2000000 --horizon 1000
"""

from __future__ import annotations

from collections.abc import Sequence

from ecodriving_common import Result, run_training_example

from mrmel_sb3 import MRMELVecEnv
from mrmel_sb3.ecodriving.experts import GLOSAExpert
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv


def make_env(raw: EcoDrivingVecEnv) -> MRMELVecEnv:
    """GLOSA alone: the expert choice is trivial, the policy learns the residual."""
    return MRMELVecEnv(raw, [GLOSAExpert(raw.layout)], active_key=raw.layout.index("active"))


def main(argv: Sequence[str] | None = None) -> Result:
    """Train MRTL, evaluate it on held-out scenarios against all human drivers, print the result.

    :param argv: command-line arguments (``None``: ``sys.argv[1:]``); see ``--help``
    """
    return run_training_example("mrtl", __doc__, make_env, argv)


if __name__ == "__main__":
    main()
