"""The deferral buffer: de-duplication, bounds, threads, and durability under SIGKILL."""
import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

from learner.buffer import Cases, DeferralBuffer

ROOT = Path(__file__).resolve().parents[1]


def make_cases(start, n, width=5, reason="uncertain", scene="s"):
    # Case number v is stored as (v // 100, v % 100, 0.5, ...): exact in float16, so distinct.
    v = np.arange(start, start + n)
    features = np.full((n, width), 0.5)
    features[:, 0], features[:, 1] = v // 100, v % 100
    return Cases(features=features, pk=np.ones((n, 4)), label=features[:, :4] * 2.0, scale=np.ones(n),
                 m_eff=np.full(n, 10.0), count=np.full(n, 2), friction=np.full(n, 0.2),
                 reason=np.array([reason] * n, dtype=object), g_dt=1 / 6, method="box2d-lite",
                 feature_spec="k2-nb1-v1", scene=scene, model_version="v1")


def test_append_deduplicates_and_summarises(tmp_path):
    buffer = DeferralBuffer(tmp_path / "b.sqlite")
    assert buffer.append(make_cases(0, 10)) == 10
    # The same features again (and a near-duplicate below float16 resolution) are not stored.
    again = make_cases(0, 10)
    again.features[:, 2] += 1e-5
    assert buffer.append(again) == 0
    assert buffer.append(make_cases(5, 10, reason="out_of_domain", scene="t")) == 5
    summary = buffer.summary()
    assert summary == {"size": 15, "by_reason": {"uncertain": 10, "out_of_domain": 5}, "by_scene": {"s": 10, "t": 5}}
    loaded = buffer.load("box2d-lite", "k2-nb1-v1")
    assert loaded["features"].shape == (15, 5)
    assert np.allclose(loaded["label"], loaded["features"][:, :4] * 2.0)
    assert np.allclose(loaded["label"][0], [0.0, 0.0, 1.0, 1.0])
    assert buffer.load("soft-step", "k2-nb1-v1")["features"].shape[0] == 0
    buffer.close()


def case_numbers(buffer):
    features = buffer.load("box2d-lite", "k2-nb1-v1")["features"]
    return (features[:, 0] * 100 + features[:, 1]).astype(int)


def test_buffer_is_bounded_and_drops_the_oldest_first(tmp_path):
    buffer = DeferralBuffer(tmp_path / "b.sqlite", max_cases=25)
    for start in range(0, 40, 10):
        buffer.append(make_cases(start, 10))
    assert buffer.size() == 25
    kept = case_numbers(buffer)
    assert kept.min() == 15 and kept.max() == 39


def test_buffer_takes_appends_from_many_threads(tmp_path):
    buffer = DeferralBuffer(tmp_path / "b.sqlite")
    errors = []

    def writer(k):
        try:
            for j in range(5):
                buffer.append(make_cases(1000 * k + 10 * j, 10))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert buffer.size() == 4 * 5 * 10


def run_queued_behind_a_commit(buffer, writer, n):
    """writer(0) .. writer(n - 1) in threads, all started while the connection lock is held (a
    commit in progress), so each queues its append; returns once they have all finished."""
    with buffer._lock:
        threads = [threading.Thread(target=writer, args=(k,)) for k in range(n)]
        for t in threads:
            t.start()
        while len(buffer._queue) < n:
            threading.Event().wait(0.001)
    for t in threads:
        t.join()


def test_appends_waiting_on_a_commit_share_the_next_one(tmp_path):
    buffer = DeferralBuffer(tmp_path / "b.sqlite")
    statements = []
    buffer._db.set_trace_callback(statements.append)
    results = {}

    def writer(k):
        results[k] = buffer.append(make_cases(100 * k, 10 - k))

    # While a commit is in progress (the connection lock held), three appends queue up.
    run_queued_behind_a_commit(buffer, writer, 3)
    # Each learns its own count, all are stored, and one transaction committed them.
    assert results == {0: 10, 1: 9, 2: 8}
    assert buffer.size() == 27
    assert statements.count("COMMIT") == 1


def test_a_failed_group_commit_stores_nothing_and_every_writer_hears_it(tmp_path):
    buffer = DeferralBuffer(tmp_path / "b.sqlite", max_cases=5)
    buffer.append(make_cases(0, 3))
    # The bound's clean-up fails inside the transaction: the inserts roll back with it.
    buffer._db.execute("CREATE TRIGGER refuse BEFORE DELETE ON cases BEGIN SELECT RAISE(ABORT, 'disk says no'); END")
    errors = {}

    def writer(k):
        try:
            buffer.append(make_cases(100 * (k + 1), 2))
        except Exception as exc:
            errors[k] = str(exc)

    run_queued_behind_a_commit(buffer, writer, 2)
    assert errors == {0: "deferral buffer commit failed: disk says no", 1: "deferral buffer commit failed: disk says no"}
    assert buffer.size() == 3
    assert not buffer._queue


def test_bad_bound_is_refused(tmp_path):
    with pytest.raises(ValueError):
        DeferralBuffer(tmp_path / "b.sqlite", max_cases=0)


WRITER = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {root!r})
    sys.path.insert(0, {tests!r})
    from test_learner_buffer import make_cases
    from learner.buffer import DEFAULT_MAX_CASES
    from learner.buffer_location import open_buffer
    buffer = open_buffer({location!r}, DEFAULT_MAX_CASES)
    start = 0
    while True:
        buffer.append(make_cases(start, 7))
        print(start + 7, flush=True)   # acknowledged: every case below this number is committed
        start += 7
        time.sleep(0.002)
""")


def acknowledged_before_sigkill(location, at_least=140):
    """Run a writer appending to the buffer at `location` until it has acknowledged `at_least`
    cases, SIGKILL it, and return how many it acknowledged."""
    code = WRITER.format(root=str(ROOT), tests=str(ROOT / "tests"), location=str(location))
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    acknowledged = 0
    try:
        for line in proc.stdout:
            acknowledged = int(line)
            if acknowledged >= at_least:
                break
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL and acknowledged >= at_least
    return acknowledged


def test_every_acknowledged_case_survives_sigkill(tmp_path):
    path = tmp_path / "b.sqlite"
    acknowledged = acknowledged_before_sigkill(path)
    buffer = DeferralBuffer(path)
    assert set(range(acknowledged)) <= set(case_numbers(buffer).tolist())
