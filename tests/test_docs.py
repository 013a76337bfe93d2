"""The Sphinx documentation builds with warnings as errors, and every code snippet it includes runs.

The build is the one of ``docs/conf.py``: ``python -m sphinx -W --keep-going -b html docs <out>``. The
snippets are the files of ``docs/snippets/`` that the guide pages include with ``literalinclude``.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
SNIPPETS = sorted((DOCS / "snippets").glob("*.py"))
#: snippet -> module it needs (skipped without it)
NEEDS = {
    "contrib.py": "sb3_contrib",
    "ecodriving_train.py": "libsumo",
    "ecodriving_fixed.py": "libsumo",
    "ecodriving_experts.py": "libsumo",
    "slot_callbacks.py": "libsumo",
}


def _env(tmp_path: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    env.setdefault("MRMEL_SB3_CACHE", str(tmp_path / "cache"))  # scenario builds never go to ~/.cache
    env["OMP_NUM_THREADS"] = "1"  # tiny networks; the machine is shared
    return env


def test_docs_build_without_warnings(tmp_path: Path) -> None:
    pytest.importorskip("sphinx", reason="Sphinx is not installed (pip install sphinx sphinx-rtd-theme)")
    pytest.importorskip("sphinx_rtd_theme", reason="sphinx-rtd-theme is not installed")
    out = tmp_path / "html"
    cmd = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-b", "html", "-d", str(tmp_path / "doctrees")]
    proc = subprocess.run(
        [*cmd, str(DOCS), str(out)], capture_output=True, text=True, timeout=600, cwd=ROOT, env=_env(tmp_path)
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]

    policies = (out / "modules" / "policies.html").read_text(encoding="utf-8")
    assert "MRMELPolicy" in policies
    assert 'id="mrmel_sb3.policies.MRMELPolicy"' in policies  # autodoc documented the class itself
    for page in ("index", "guide/install", "guide/quickstart", "guide/experts", "guide/ecodriving", "guide/ecosystem"):
        assert (out / f"{page}.html").is_file(), page
    # the CLI reference is the parser's own --help
    assert "usage: mrmel-sb3 train" in (out / "guide" / "ecodriving.html").read_text(encoding="utf-8")


@pytest.mark.slow
@pytest.mark.parametrize("snippet", SNIPPETS, ids=[p.name for p in SNIPPETS])
def test_docs_snippet_runs(snippet: Path, tmp_path: Path) -> None:
    needed = NEEDS.get(snippet.name)
    if needed is not None and importlib.util.find_spec(needed) is None:
        pytest.skip(f"{snippet.name} needs {needed}")
    proc = subprocess.run(
        [sys.executable, str(snippet)], capture_output=True, text=True, timeout=600, cwd=tmp_path, env=_env(tmp_path)
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
