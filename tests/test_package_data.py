"""The wheel carries what the installed package reads: the configs, rl-zoo3's hyperparameters, the data."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: seconds the build may take: a limit for a hung build on a loaded machine, not a speed check
SUBPROCESS_TIMEOUT = 600


def test_the_wheel_ships_the_rl_zoo3_hyperparameters(tmp_path: Path) -> None:
    """``pip install mrmel-sb3`` (a wheel) has ``configs/rl_zoo3/*.yml`` beside the experiment configs."""
    import shutil
    import zipfile

    pytest.importorskip("setuptools")
    pytest.importorskip("wheel")
    src = tmp_path / "src"  # a clean copy: no stale build/ of the checkout can leak into the wheel
    shutil.copytree(ROOT / "mrmel_sb3", src / "mrmel_sb3", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("setup.cfg", "pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "wheel",
        "--no-deps",
        "--no-build-isolation",
        "-q",
        "-w",
        str(tmp_path),
        str(src),
    ]
    built = subprocess.run(cmd, capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)
    assert built.returncode == 0, built.stderr
    (wheel,) = tmp_path.glob("mrmel_sb3-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = {
        f"mrmel_sb3/configs/rl_zoo3/{p.name}" for p in (ROOT / "mrmel_sb3" / "configs" / "rl_zoo3").glob("*.yml")
    }
    assert expected and expected <= names, sorted(n for n in names if "configs" in n)
    assert "mrmel_sb3/configs/mrmel.yaml" in names
