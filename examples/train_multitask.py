"""Multi-task RL from scratch: the policy's residual is the whole action (zero expert), context-conditioned.

Usage::

    python examples/train_multitask.py                # ~2 minutes on 2 cores, small network
    python examples/train_multitask.py --paper --timesteps 2000000 --horizon 1000
"""

from __future__ import annotations

from collections.abc import Sequence

from ecodriving_common import Result, run_training_example

from mrmel_sb3 import MRMELVecEnv, ZeroExpert
from mrmel_sb3.ecodriving.vec_env import EcoDrivingVecEnv


def make_env(raw: EcoDrivingVecEnv) -> MRMELVecEnv:
    """The zero expert alone: the applied action is the residual (default bounds: ±3 m/s², the env's range)."""
    return MRMELVecEnv(raw, [ZeroExpert()], active_key=raw.layout.index("active"))


def main(argv: Sequence[str] | None = None) -> Result:
    """Train multi-task RL, evaluate it on held-out scenarios against all human drivers, print the result.

    :param argv: command-line arguments (``None``: ``sys.argv[1:]``); see ``--help``
    """
    return run_training_example("multitask", __doc__, make_env, argv)


if __name__ == "__main__":
    main()
