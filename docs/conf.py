"""Sphinx configuration of the mrmel-sb3 documentation.

Build (warnings as errors, as the test suite does)::

    python -m sphinx -W --keep-going -b html docs docs/_build/html

The build needs no network: no intersphinx inventories are fetched.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from typing import Any

# The package is documented from this checkout, installed or not.
ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "_ext"))  # local extensions

from mrmel_sb3.version import __version__  # noqa: E402

# -- Project information ---------------------------------------------------------------------------------
project = "mrmel-sb3"
author = "mrmel-sb3 contributors"
copyright = "2026, mrmel-sb3 contributors"
version = __version__
release = __version__

# -- General configuration -------------------------------------------------------------------------------
extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
    "cli_help",  # docs/_ext/cli_help.py: ``.. cli-help:: <subcommand>``
    "exports",  # docs/_ext/exports.py: ``.. mrmel-exports::``
]
templates_path: list[str] = []
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]
source_suffix = {".rst": "restructuredtext"}
root_doc = "index"
language = "en"
pygments_style = "sphinx"

# -- autodoc ---------------------------------------------------------------------------------------------
# The docstrings are reST with ``:param:`` fields (stable-baselines3's convention): no napoleon needed.
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented_params"
autodoc_class_signature = "mixed"
autodoc_default_options = {
    "members": True,
    "undoc-members": False,
    "show-inheritance": True,
}
autoclass_content = "class"

# Everything the package imports at module level is a hard dependency, except sb3-contrib and PettingZoo
# (``mrmel_sb3.recurrent``, ``mrmel_sb3.ecodriving.parallel_env``). SUMO (libsumo, traci, sumolib) and Ray are
# imported inside functions only.
# Mock a module only where it is missing, so that an installed one is documented for real.
autodoc_mock_imports = [name for name in ("sb3_contrib", "pettingzoo") if importlib.util.find_spec(name) is None]

# A few package docstrings write an absolute value as ``|x|`` in plain text, which reST reads as an undefined
# substitution (an error). Until they are quoted as literals (````|x|````), define those substitutions as the
# text itself so that they render as written:
#   mrmel_sb3/callbacks.py:19, mrmel_sb3/vec_env.py:69, mrmel_sb3/vec_env.py:259 (|residual|),
#   mrmel_sb3/ecodriving/neuralmoves.py:21 (|grade|).

# -- HTML output -----------------------------------------------------------------------------------------
html_theme = "sphinx_rtd_theme"
html_title = f"mrmel-sb3 {release}"
html_short_title = "mrmel-sb3"
html_static_path: list[str] = []
html_show_sourcelink = False
html_theme_options = {
    "navigation_depth": 3,
    "collapse_navigation": False,
}


# -- Cross-references to the lazily exported top-level names ---------------------------------------------
# Docstrings write ``:class:`~mrmel_sb3.MRMELVecEnv``` for names that ``mrmel_sb3/__init__.py`` re-exports
# lazily; the API reference documents them where they are defined (``mrmel_sb3.vec_env.MRMELVecEnv``).
# Resolve such a reference to the defining module's object instead of leaving it unlinked.
def _resolve_top_level_alias(app: Any, env: Any, node: Any, contnode: Any) -> Any:
    if node.get("refdomain") != "py":
        return None
    target = node.get("reftarget", "")
    prefix = "mrmel_sb3."
    if not target.startswith(prefix):
        return None
    head, _, rest = target[len(prefix) :].partition(".")
    try:
        exports = importlib.import_module("mrmel_sb3")._EXPORTS
    except (ImportError, AttributeError):
        return None
    module = exports.get(head)
    if module is None:
        return None
    canonical = f"{module}.{head}" + (f".{rest}" if rest else "")
    node["reftarget"] = canonical
    domain = env.get_domain("py")
    return domain.resolve_xref(env, node.get("refdoc"), app.builder, node["reftype"], canonical, node, contnode)


def setup(app: Any) -> None:
    app.connect("missing-reference", _resolve_top_level_alias)
