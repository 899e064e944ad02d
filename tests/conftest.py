"""Shared fixtures: the example specs and a helper that writes spec text to a file."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SPECS_DIR = REPO / "specs"
SPEC_FILES = sorted(SPECS_DIR.glob("*.yaml"))


@pytest.fixture(params=SPEC_FILES, ids=[p.stem for p in SPEC_FILES])
def spec_path(request) -> Path:
    """Each spec in specs/, in turn."""
    return request.param


@pytest.fixture
def write_spec(tmp_path):
    """write_spec(text, name='spec.yaml') -> Path of a file holding `text`."""
    def write(text: str, name: str = "spec.yaml") -> Path:
        path = tmp_path / name
        path.write_text(text, encoding="utf-8")
        return path
    return write
