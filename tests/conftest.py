"""Shared fixtures: the example specs and a helper that writes spec text to a file."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

import buildcache

REPO = Path(__file__).resolve().parents[1]
SPECS_DIR = REPO / "specs"
SPEC_FILES = sorted(SPECS_DIR.glob("*.yaml"))


@pytest.fixture(scope="session", autouse=True)
def _build_cache(tmp_path_factory):
    """tests/buildcache.py builds in this run's temporary folder; under pytest-xdist in the
    parent of the workers' own (one per run), so that the workers share it."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER") and buildcache.fcntl is not None:
        base = base.parent
    buildcache.configure(base / "buildcache")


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
