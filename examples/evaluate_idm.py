"""IDM (intelligent driver model) on every AV, against the all-human baseline. No training.

The AVs drive with our vectorised IDM expert; the humans with SUMO's own car-following model. Usage::

    python examples/evaluate_idm.py                   # ~1 minute
    python examples/evaluate_idm.py --n-test 8 --horizon 1000 --eval-penetration 0.3
"""

from __future__ import annotations

from collections.abc import Sequence

from ecodriving_common import Result, run_controller_example

from mrmel_sb3.ecodriving.experts import IDMExpert


def main(argv: Sequence[str] | None = None) -> Result:
    """Evaluate IDM on held-out scenarios against all human drivers and print the result.

    :param argv: command-line arguments (``None``: ``sys.argv[1:]``); see ``--help``
    """
    return run_controller_example("idm", __doc__, IDMExpert(), argv)


if __name__ == "__main__":
    main()
