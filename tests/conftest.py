import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REFERENCE_DIR = ROOT.parent / "shared" / "reference" / "box2d-lite"
IN_CI = os.environ.get("CI") == "true"


def reference_files():
    return sorted(REFERENCE_DIR.glob("*.json.gz")) if REFERENCE_DIR.is_dir() else []


@pytest.fixture(scope="session")
def reference_dir():
    if not REFERENCE_DIR.is_dir():
        if IN_CI:
            pytest.fail(f"reference recordings missing at {REFERENCE_DIR} (required under CI=true)")
        pytest.skip(f"reference recordings not found at {REFERENCE_DIR} (checkout outside the project layout)")
    return REFERENCE_DIR
