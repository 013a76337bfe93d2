"""The package type-checks: ``mypy mrmel_sb3`` (config ``[tool.mypy]`` in pyproject.toml) reports no error."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("mypy") is None, reason="mypy is not installed (tests extra)")
def test_package_type_checks(tmp_path: Path) -> None:
    # cwd = the checkout: mypy reads its pyproject.toml and checks its mrmel_sb3 (not an installed copy);
    # a fresh cache, as in test_expert_typing, so that the result never depends on an earlier run
    result = subprocess.run(
        [sys.executable, "-m", "mypy", "--cache-dir", str(tmp_path / ".mypy_cache"), "mrmel_sb3"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert result.returncode == 0, f"mypy mrmel_sb3 failed:\n{result.stdout}{result.stderr}"
