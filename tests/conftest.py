"""Shared fixtures. Data that the tests need is copied into tests/data so the suite also runs
where ../shared is absent; tests of ../shared-only data skip with a message."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"


def _shared_dir() -> Path:
    """../shared beside the checkout; a worktree under /work/wt/NAME finds /work/shared."""
    for parent in Path(__file__).resolve().parents[1:]:
        if (parent.parent / "shared").is_dir():
            return parent.parent / "shared"
    return Path(__file__).resolve().parents[1].parent / "shared"


SHARED = _shared_dir()


@pytest.fixture(scope="session")
def conventions_vectors() -> dict:
    return json.loads((DATA / "conventions.json").read_text())


@pytest.fixture(scope="session")
def kogeto_frame_path() -> Path:
    path = SHARED / "data" / "kogeto" / "img3.jpg"
    if not path.exists():
        pytest.skip(f"real Kogeto frame not available ({path} is absent)")
    return path
