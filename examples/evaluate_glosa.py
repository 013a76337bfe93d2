"""GLOSA (green light optimal speed advisory) on every AV, against the all-human baseline. No training.

Usage::

    python examples/evaluate_glosa.py                 # ~1 minute
    python examples/evaluate_glosa.py --n-test 8 --horizon 1000 --eval-penetration 0.3
"""

from __future__ import annotations

from collections.abc import Sequence

from ecodriving_common import Result, run_controller_example

from mrmel_sb3.ecodriving.experts import GLOSAExpert


def main(argv: Sequence[str] | None = None) -> Result:
    """Evaluate GLOSA on held-out scenarios against all human drivers and print the result.

    :param argv: command-line arguments (``None``: ``sys.argv[1:]``); see ``--help``
    """
    return run_controller_example("glosa", __doc__, GLOSAExpert(), argv)


if __name__ == "__main__":
    main()
