"""The result tables of the README, the docs and the research log are what ``tools/readme_tables.py`` makes
from the committed result files."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from helpers_envs import load_script

ROOT = Path(__file__).resolve().parents[1]


def _tool():
    return load_script(ROOT / "tools" / "readme_tables.py")


def _names(tool, path: Path) -> list[str]:
    return [m.group("name") for m in tool._pattern(path).finditer(path.read_text())]


def test_readme_tables_equal_what_the_command_makes():
    tool = _tool()
    assert {"quickstart", "reproduction"} <= set(_names(tool, tool.README))
    assert tool.stale_blocks(tool.README.read_text(), tool.README) == [], "run python tools/readme_tables.py"


def test_results_page_tables_equal_what_the_command_makes():
    tool = _tool()
    page = tool.RESULTS_RST
    assert {"quickstart", "reproduction", "reproduction-seed0", "reproduction-times", "default-reproduction",
            "default-reproduction-times", "sweep", "sweep32"} <= set(_names(tool, page))  # fmt: skip
    assert tool.stale_blocks(page.read_text(), page) == [], "run python tools/readme_tables.py"


def test_every_target_is_up_to_date_and_the_check_passes(capsys: pytest.CaptureFixture[str]):
    tool = _tool()
    paths = tool.targets()
    assert tool.RESULTS_RST in paths and any(p.parent == tool.RESEARCH_LOG for p in paths)
    assert tool.main(["--check"]) == 0, capsys.readouterr().out


def test_the_results_page_has_the_readme_headline_as_rst():
    tool = _tool()
    md, rst = tool.README.read_text(), tool.RESULTS_RST.read_text()
    row = next(line for line in md.splitlines() if line.startswith("| mrmel |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert "   * - mrmel\n" + "".join(f"     - {c}\n" for c in cells[1:]) in rst


@pytest.mark.parametrize("target", ["README.md", "docs/guide/results.rst"])
def test_a_hand_edited_number_is_caught(target: str):
    tool = _tool()
    path = ROOT / target
    text = path.read_text()
    block = next(m for m in tool._pattern(path).finditer(text) if m.group("name") == "quickstart")
    number = re.search(r"\d+\.\d\d", block.group("body")).group(0)  # the first measured number of the table
    edited = text.replace(block.group("body"), block.group("body").replace(number, f"{float(number) + 1:.2f}", 1), 1)
    assert edited != text and tool.stale_blocks(edited, path) == ["quickstart"]


def test_to_rst_keeps_every_row_and_quotes_code():
    tool = _tool()
    md = "| a | `b` |\n| --- | ---: |\n| x `y` | |\n\n| c |\n| --- |\n| d |\n"
    rst = tool.to_rst(md)
    assert rst.count(".. list-table::") == 2
    assert "   * - x ``y``\n     -\n" in rst and "     - ``b``" in rst and "   * - d" in rst
    with pytest.raises(ValueError, match="not a Markdown table"):
        tool.to_rst("just text\nmore")


def test_an_unknown_block_is_refused():
    tool = _tool()
    with pytest.raises(ValueError, match="unknown"):
        tool.render("<!-- generated: nope -->\n<!-- end generated -->", tool.README)


def test_the_readme_is_a_front_page():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 300
    assert "python -m pytest -q" in text and "torch==2.13.0" in text
    assert "<!-- generated: generic-benchmark -->" in text  # the plugin on gymnasium tasks


def test_the_research_log_index_lists_every_entry():
    tool = _tool()
    index = (tool.RESEARCH_LOG / "README.md").read_text()
    entries = sorted(p.name for p in tool.RESEARCH_LOG.glob("*.md") if p.name != "README.md")
    assert entries and all(re.fullmatch(r"\d{4}-\d\d-\d\d-[\w-]+\.md", e) for e in entries)
    assert all(f"]({e})" in index for e in entries)


#: how the project must not speak of itself (it speaks of its releases and results)
_FORBIDDEN = re.compile(r"session|\bstop [0-9]|issue ?#?[0-9]", re.I)


def test_the_project_speaks_of_its_releases_and_results():
    files = [ROOT / "README.md", ROOT / "CHANGELOG.md"]
    for folder in ("docs", "results", "tools", "research"):
        files += [p for p in (ROOT / folder).rglob("*") if p.is_file() and "_build" not in p.parts]
    hits = []
    for path in files:
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue  # figures and archives
        hits += [
            f"{path.relative_to(ROOT)}:{i}" for i, line in enumerate(text.splitlines(), 1) if _FORBIDDEN.search(line)
        ]
    assert hits == []
