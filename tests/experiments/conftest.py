"""Fixtures of the experiments' tests."""

from __future__ import annotations

import pytest


@pytest.fixture
def figures(monkeypatch: pytest.MonkeyPatch) -> list:
    """The matplotlib Figures the plot commands save, in order (each still holds its axes and artists)."""
    from mrmel_sb3.experiments import plots

    saved: list = []
    original = plots._save

    def keep(fig, out_file):
        saved.append(fig)
        return original(fig, out_file)

    monkeypatch.setattr(plots, "_save", keep)
    return saved
