"""The ``Expert`` protocol accepts natural user code under mypy (and still rejects non-experts)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

USER_CODE = textwrap.dedent(
    """
    import numpy as np

    from mrmel_sb3.experts import ConstantExpert, Expert, ZeroExpert
    from mrmel_sb3.registry import ExpertSpec, make_experts


    class ClassAttributeName:
        name = "mine"

        def act(self, obs: np.ndarray) -> np.ndarray:  # the package's own example style
            return np.zeros((len(obs), 1), dtype=np.float32)


    class InstanceName:
        def __init__(self) -> None:
            self.name = "named"

        def act(self, obs: np.ndarray) -> np.ndarray:
            return obs[:, :1]

        def reset_envs(self, indices: np.ndarray) -> None:
            pass


    class PropertyName:
        @property
        def name(self) -> str:
            return "prop"

        def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
            return obs["position"]


    pool: list[Expert] = [ClassAttributeName(), InstanceName(), PropertyName(), ZeroExpert(), ConstantExpert(0.1)]
    specs: list[ExpertSpec] = [ClassAttributeName(), "zero", {"name": "const_acc", "value": 0.2}]
    built: list[Expert] = make_experts(specs)
    """
)

NOT_AN_EXPERT = textwrap.dedent(
    """
    import numpy as np

    from mrmel_sb3.experts import Expert


    class NoAct:
        name = "no_act"


    class WrongReturn:
        name = "wrong"

        def act(self, obs: np.ndarray) -> str:
            return "x"


    a: Expert = NoAct()
    b: Expert = WrongReturn()
    """
)


def run_mypy(tmp_path: Path, code: str) -> subprocess.CompletedProcess[str]:
    path = tmp_path / "user_experts.py"
    path.write_text(code)
    # MYPYPATH first: check this checkout's mrmel_sb3, not an installed copy.
    env = {**os.environ, "MYPYPATH": str(ROOT)}
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "mypy",
            "--follow-imports=silent",
            "--disallow-untyped-defs",
            "--cache-dir",
            str(tmp_path / ".mypy_cache"),
            str(path),
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("mypy") is None, reason="mypy is not installed (tests extra)")
def test_expert_protocol_accepts_natural_user_code_and_rejects_non_experts(tmp_path: Path) -> None:
    good = run_mypy(tmp_path, USER_CODE)
    assert good.returncode == 0, good.stdout
    bad = run_mypy(tmp_path, NOT_AN_EXPERT)
    assert bad.returncode == 1, bad.stdout
    assert 'user_experts.py:18: error: Incompatible types in assignment (expression has type "NoAct"' in bad.stdout
    assert (
        'user_experts.py:19: error: Incompatible types in assignment (expression has type "WrongReturn"' in bad.stdout
    )
