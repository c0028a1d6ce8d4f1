"""The deferral buffer in PostgreSQL: the SQLite buffer's dedupe, bound, group commit and
durability under SIGKILL, on a real server (a throwaway cluster), shared by several processes."""
import threading

import pytest

psycopg = pytest.importorskip("psycopg", reason="the PostgreSQL buffer needs psycopg (the dev extra)")

from learner.buffer import BufferUnavailable  # noqa: E402
from learner.buffer_location import open_buffer  # noqa: E402
from learner.buffer_pg import TABLE, PostgresBuffer, redacted  # noqa: E402
from test_learner_buffer import (acknowledged_before_sigkill, case_numbers, make_cases,  # noqa: E402
                                 run_queued_behind_a_commit)


def stored_rows(url):
    """The rows in the table, counted by the server itself."""
    with psycopg.connect(url) as db:
        return db.execute(f"SELECT COUNT(*) FROM {TABLE}").fetchone()[0]


def test_append_deduplicates_summarises_and_loads_as_sqlite_does(postgres_url, tmp_path):
    buffers = [open_buffer(postgres_url, 200_000), open_buffer(str(tmp_path / "b.sqlite3"), 200_000)]
    assert isinstance(buffers[0], PostgresBuffer)
    for buffer in buffers:
        assert buffer.append(make_cases(0, 10)) == 10
        again = make_cases(0, 10)
        again.features[:, 2] += 1e-5  # below float16's resolution: the same keys
        assert buffer.append(again) == 0
        assert buffer.append(make_cases(5, 10, reason="out_of_domain", scene="t")) == 5
    pg, lite = (b.summary() for b in buffers)
    assert pg == lite == {"size": 15, "by_reason": {"uncertain": 10, "out_of_domain": 5}, "by_scene": {"s": 10, "t": 5}}
    loaded = [b.load("box2d-lite", "k2-nb1-v1") for b in buffers]
    for key in loaded[1]:
        if key != "id":  # ids are each database's own
            assert (loaded[0][key] == loaded[1][key]).all(), key
    assert buffers[0].load("soft-step", "k2-nb1-v1")["features"].shape[0] == 0
    assert stored_rows(postgres_url) == 15
    for buffer in buffers:
        buffer.close()


def test_bounded_oldest_first_across_two_processes_sharing_it(postgres_url):
    first, second = PostgresBuffer(postgres_url, max_cases=25), PostgresBuffer(postgres_url, max_cases=25)
    for start in range(0, 40, 10):
        (first if start % 20 else second).append(make_cases(start, 10))
    assert first.size() == second.size() == stored_rows(postgres_url) == 25
    kept = case_numbers(first)
    assert kept.min() == 15 and kept.max() == 39
    first.close()
    second.close()


def test_appends_from_many_threads_and_connections_keep_the_bound_exactly(postgres_url):
    buffers = [PostgresBuffer(postgres_url, max_cases=150) for _ in range(3)]
    errors = []

    def writer(k):
        try:
            for j in range(5):
                buffers[k % 3].append(make_cases(1000 * k + 10 * j, 10))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert stored_rows(postgres_url) == buffers[0].size() == 150
    for buffer in buffers:
        buffer.close()


def test_appends_waiting_on_a_commit_share_one_transaction(postgres_url):
    buffer = PostgresBuffer(postgres_url)
    commits = []
    original = buffer._commit
    buffer._commit = lambda group: (commits.append(len(group)), original(group))
    results = {}

    def writer(k):
        results[k] = buffer.append(make_cases(100 * k, 10 - k))

    run_queued_behind_a_commit(buffer, writer, 3)
    assert results == {0: 10, 1: 9, 2: 8}
    assert commits == [3]
    assert stored_rows(postgres_url) == 27
    buffer.close()


def test_a_failed_commit_stores_nothing_and_says_so(postgres_url):
    buffer = PostgresBuffer(postgres_url, max_cases=5)
    buffer.append(make_cases(0, 3))
    with psycopg.connect(postgres_url, autocommit=True) as db:  # the bound's clean-up fails
        db.execute("CREATE FUNCTION refuse() RETURNS trigger LANGUAGE plpgsql AS "
                   "$$ BEGIN RAISE EXCEPTION 'disk says no'; END $$")
        db.execute(f"CREATE TRIGGER refuse BEFORE DELETE ON {TABLE} FOR EACH ROW EXECUTE FUNCTION refuse()")
    with pytest.raises(BufferUnavailable, match="disk says no"):
        buffer.append(make_cases(100, 4))
    assert buffer.size() == stored_rows(postgres_url) == 3
    buffer.close()


def test_a_server_that_is_not_there_is_buffer_unavailable_naming_it_without_its_password():
    from postgres_server import free_port

    url = f"postgresql://someone:secret@127.0.0.1:{free_port()}/nothing"
    with pytest.raises(BufferUnavailable) as caught:
        PostgresBuffer(url)
    assert "secret" not in str(caught.value) and "someone:***@127.0.0.1" in str(caught.value)
    assert redacted("postgresql://u@h:5/d") == "postgresql://u@h:5/d"


def test_every_acknowledged_case_survives_sigkill_of_its_writer(postgres_url):
    acknowledged = acknowledged_before_sigkill(postgres_url)
    buffer = PostgresBuffer(postgres_url)
    assert set(range(acknowledged)) <= set(case_numbers(buffer).tolist())
    assert buffer.size() == stored_rows(postgres_url) >= acknowledged
    buffer.close()
