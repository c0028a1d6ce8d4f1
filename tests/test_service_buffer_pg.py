"""`serve --buffer-url postgresql://...`: one process's deferred cases in PostgreSQL, acknowledged
only once committed there, counted by the server itself before and after a kill -9."""
import signal

import httpx
import pytest

psycopg = pytest.importorskip("psycopg", reason="the PostgreSQL buffer needs psycopg (the dev extra)")

from bench.launcher import start_server  # noqa: E402
from learner.buffer_pg import TABLE  # noqa: E402
from server_process import running_server  # noqa: E402
from service.settings import Settings  # noqa: E402


def counted(url):
    with psycopg.connect(url) as db:
        return db.execute(f"SELECT COUNT(*) FROM {TABLE}").fetchone()[0]


def test_a_bad_buffer_url_names_the_setting():
    with pytest.raises(ValueError, match="buffer_url"):
        Settings.from_env({"HYBRID_IMPULSE_BUFFER_URL": "sqlite:///elsewhere.db"})


def test_acknowledged_cases_are_rows_in_postgresql_and_survive_kill_minus_nine(tmp_path, postgres_url):
    proc, url = start_server(tmp_path / "data", tmp_path / "first.log", "--buffer-url", postgres_url)
    try:
        with httpx.Client(base_url=url, timeout=120) as http:
            worlds = [http.post("/v1/worlds", json={"scene": s, "solver": "hybrid"}).json()["world_id"]
                      for s in ("bomb_box_-25", "bomb_stack_0")]
            deferred = 0
            for _ in range(3):
                for world in worlds:
                    r = http.post(f"/v1/worlds/{world}/step", json={"steps": 20})
                    assert r.status_code == 200, r.text
                    deferred += r.json()["stats"]["deferred"]
            assert deferred > 0
            acknowledged = http.get("/v1/learner/buffer").json()["size"]
            assert acknowledged > 0 and counted(postgres_url) == acknowledged
            assert not (tmp_path / "data" / "buffer.sqlite3").exists()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert counted(postgres_url) >= acknowledged
    with running_server(tmp_path / "data", tmp_path / "second.log", "--buffer-url", postgres_url) as (_, url):
        with httpx.Client(base_url=url, timeout=60) as http:
            assert http.get("/v1/learner/buffer").json()["size"] == counted(postgres_url)
