"""The README's result tables are what ``tools/readme_tables.py`` makes from the committed result files."""

from __future__ import annotations

from pathlib import Path

from helpers_envs import load_script

ROOT = Path(__file__).resolve().parents[1]


def _tool():
    return load_script(ROOT / "tools" / "readme_tables.py")


def test_readme_tables_equal_what_the_command_makes():
    tool = _tool()
    text = (ROOT / "README.md").read_text()
    names = [m.group("name") for m in tool.BLOCK.finditer(text)]
    assert {"task-check", "quickstart", "sweep", "reproduction", "reproduction-seed0", "reproduction-times",
            "training-throughput", "default-reproduction", "default-reproduction-times"} <= set(names)  # fmt: skip
    assert tool.stale_blocks(text) == [], "run python tools/readme_tables.py"


def test_a_hand_edited_number_is_caught():
    tool = _tool()
    text = (ROOT / "README.md").read_text()
    import re

    block = next(m for m in tool.BLOCK.finditer(text) if m.group("name") == "task-check")
    number = re.search(r"\d+\.\d\d", block.group("body")).group(0)  # the first measured number of the table
    edited = text.replace(block.group("body"), block.group("body").replace(number, f"{float(number) + 1:.2f}", 1), 1)
    assert edited != text and tool.stale_blocks(edited) == ["task-check"]
