"""``.. cli-help:: plot curves``: the ``--help`` output of a ``mrmel-sb3`` subcommand, as a literal block.

The help text is produced at build time by running ``python -m mrmel_sb3.experiments.cli <words> --help`` from the
checkout being documented, so the CLI reference cannot fall behind the parser.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from docutils import nodes
from sphinx.util.docutils import SphinxDirective

ROOT = Path(__file__).resolve().parents[2]


def cli_help(words: list[str]) -> str:
    """The help text of ``mrmel-sb3 <words>``, wrapped at 100 columns.

    :param words: subcommand words, e.g. ``["plot", "curves"]`` (empty: the top-level help)
    """
    env = dict(os.environ, COLUMNS="100", PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run(
        [sys.executable, "-m", "mrmel_sb3.experiments.cli", *words, "--help"],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=120,
        check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"mrmel-sb3 {' '.join(words)} --help failed ({proc.returncode}): {proc.stderr.strip()}")
    return proc.stdout.rstrip()


class CliHelp(SphinxDirective):
    """Insert the ``--help`` text of a ``mrmel-sb3`` subcommand."""

    optional_arguments = 10
    has_content = False

    def run(self) -> list[nodes.Node]:
        try:
            text = cli_help(list(self.arguments))
        except (RuntimeError, subprocess.TimeoutExpired) as err:
            raise self.error(str(err)) from None
        block = nodes.literal_block(text, text)
        block["language"] = "text"
        return [block]


def setup(app: Any) -> dict[str, Any]:
    app.add_directive("cli-help", CliHelp)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
