import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# The C++ Box2D-Lite recordings, copied into the repository (tests/data/REFERENCE.md).
REFERENCE_DIR = ROOT / "tests" / "data" / "box2d-lite"
IN_CI = os.environ.get("CI") == "true"


def reference_files():
    return sorted(REFERENCE_DIR.glob("*.json.gz")) if REFERENCE_DIR.is_dir() else []


@pytest.fixture(scope="session")
def reference_dir():
    if not reference_files():
        pytest.fail(f"reference recordings missing at {REFERENCE_DIR}")
    return REFERENCE_DIR
