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


@pytest.fixture(scope="session")
def postgres_server():
    """The URL of a throwaway PostgreSQL cluster for the session (tests/postgres_server.py); a test
    that needs one and cannot have it fails under CI=true and is skipped elsewhere."""
    from postgres_server import PostgresUnavailable, postgres_cluster

    try:
        cluster = postgres_cluster()
        url = cluster.__enter__()
    except PostgresUnavailable as exc:
        (pytest.fail if IN_CI else pytest.skip)(f"no PostgreSQL for this test: {exc}")
    try:
        yield url
    finally:
        cluster.__exit__(None, None, None)


@pytest.fixture
def postgres_url(postgres_server):
    """A fresh, empty database in the session's cluster (its URL): no test sees another's tables."""
    import uuid

    import psycopg

    name = f"t_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(postgres_server, autocommit=True) as admin:
        admin.execute(f"CREATE DATABASE {name}")
    return postgres_server.rsplit("/", 1)[0] + f"/{name}"
