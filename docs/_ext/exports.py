"""``.. mrmel-exports::``: the table of names ``mrmel_sb3`` exports, each linked to where it is defined.

Read from ``mrmel_sb3._EXPORTS`` (the lazy top-level imports) at build time, so the table follows the
package.
"""

from __future__ import annotations

import importlib
from typing import Any

from docutils import nodes
from docutils.statemachine import StringList
from sphinx.util.docutils import SphinxDirective


class MrmelExports(SphinxDirective):
    """A two-column list table: top-level name, defining module."""

    has_content = False

    def run(self) -> list[nodes.Node]:
        exports: dict[str, str] = importlib.import_module("mrmel_sb3")._EXPORTS
        lines = [
            ".. list-table::",
            "   :header-rows: 1",
            "",
            "   * - ``from mrmel_sb3 import ...``",
            "     - defined in",
        ]
        for name, module in sorted(exports.items(), key=lambda item: (item[1], item[0])):
            lines += [f"   * - :py:obj:`~{module}.{name}`", f"     - :py:mod:`{module}`"]
        container = nodes.container()
        self.state.nested_parse(StringList(lines, source="mrmel-exports"), self.content_offset, container)
        return container.children


def setup(app: Any) -> dict[str, Any]:
    app.add_directive("mrmel-exports", MrmelExports)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
