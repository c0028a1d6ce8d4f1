"""A smoke run of `hybrid-impulse bench service --shards 1` (tiny load): the single process, one
shard behind the ingress and straight, and the trivial handler all answer every request; the
numbers are the command's, not the test's."""
import json

import pytest

pytest.importorskip("ray", reason="the shards run on Ray (the dev extra)")


def test_bench_service_side_by_side_runs_end_to_end(tmp_path):
    from cli.main import main

    out = tmp_path / "bench.json"
    assert main(["bench", "service", "--shards", "1", "--clients", "2", "--duration", "0.5", "--rounds", "1",
                 "--solver", "analytic", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    rows = result["rows"]
    assert set(rows) == {"single", "shards=1", "shards=1 direct", "trivial"}
    for row in rows.values():
        assert row["requests"] > 0 and row["errors"] == 0 and row["p99_ms"] > 0
    assert [bar for bar, _, _ in result["bars"]][-1] == "single requests/s >= 0.85x trivial"
