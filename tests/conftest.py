import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROBOTS = REPO / "robots"


def peter_data_dir() -> Path:
    """The real PETER measurements: $SOFTTWIN_PETER_DATA or the repository's data/peter."""
    return Path(os.environ.get("SOFTTWIN_PETER_DATA", REPO / "data" / "peter"))


@pytest.fixture
def peter():
    from softtwin.model.robot import load_robot

    return load_robot(ROBOTS / "peter.toml")


@pytest.fixture
def peter_data():
    d = peter_data_dir()
    assert d.is_dir(), f"real PETER data not found at {d} (the repository's data/peter, or $SOFTTWIN_PETER_DATA)"
    return d
