"""``python -m mrmel_sb3``: the ``mrmel-sb3`` command line (:mod:`mrmel_sb3.experiments.cli`)."""

import sys

from mrmel_sb3.experiments.cli import main

if __name__ == "__main__":
    sys.exit(main())
