"""The service as users run it: a real uvicorn process on 127.0.0.1, and kill -9 durability."""
import json
import signal
import threading

import httpx
import pytest

from engine import World, load_scene
from server_process import running_server
from bench.launcher import start_server


def test_real_server_on_loopback_steps_like_the_engine(tmp_path):
    # -X importtime's list of every module the process imported: a `serve` with no flag loads no Ray.
    importtime = {"PYTHONPROFILEIMPORTTIME": "1"}
    with running_server(tmp_path / "data", tmp_path / "server.log", env=importtime) as (proc, url):
        assert url.startswith("http://127.0.0.1:")
        with httpx.Client(base_url=url, timeout=30) as http:
            created = http.post("/v1/worlds", json={"scene": "pyramid_11", "solver": "analytic"})
            assert created.status_code == 201
            location = created.headers["location"]
            stepped = http.post(f"{location}/step", json={"steps": 100}).json()
            direct = World(load_scene("pyramid_11"))
            direct.step(100)
            assert stepped["state"] == direct.state()
            assert http.post(f"{location}/step", content=b'{"steps": NaN}',
                             headers={"content-type": "application/json"}).status_code == 422
            assert http.post(f"{location}/step", content=b"{" + b" " * 2_000_000 + b"}",
                             headers={"content-type": "application/json"}).status_code == 413
            assert http.delete(location).status_code == 204
            assert http.get(location).status_code == 404
            assert 'route="/v1/worlds/{world_id}/step"' in http.get("/metrics").text
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(15) in (0, -signal.SIGTERM)  # uvicorn re-raises the signal once it has shut down
    log = (tmp_path / "server.log").read_text()
    assert "Application shutdown complete" in log and "Traceback" not in log
    imported = {line.rsplit("|", 1)[1].strip() for line in log.splitlines() if line.startswith("import time:")}
    assert "service.app" in imported and "uvicorn" in imported  # the list is there
    assert not {m for m in imported if m == "ray" or m.startswith(("ray.", "service.shards"))}


def test_kill_minus_nine_loses_no_acknowledged_buffer_case(tmp_path):
    pytest.importorskip("learner.buffer", reason="needs the learner's DeferralBuffer (learner/buffer.py)")
    data = tmp_path / "data"
    scenes = ["bomb_box_-50", "bomb_box_-25", "bomb_box_25", "bomb_stack_0"]
    proc, url = start_server(data, tmp_path / "first.log")
    try:
        with httpx.Client(base_url=url, timeout=60) as http:
            worlds = [http.post("/v1/worlds", json={"scene": s, "solver": "hybrid"}).json() for s in scenes]
            model = http.get("/v1/learner/models").json()["active"]
            deferred = 0
            for _ in range(3):
                for world in worlds:
                    r = http.post(f"/v1/worlds/{world['world_id']}/step", json={"steps": 20})
                    assert r.status_code == 200, r.text
                    deferred += r.json()["stats"]["deferred"]
            assert deferred > 0, "no step deferred anything: nothing to check"
            acknowledged = http.get("/v1/learner/buffer").json()
            assert acknowledged["size"] > 0

            # More steps in flight from other threads while the server is killed.
            def keep_stepping(world_id):
                with httpx.Client(base_url=url, timeout=60) as client:
                    try:
                        while True:
                            client.post(f"/v1/worlds/{world_id}/step", json={"steps": 5})
                    except httpx.HTTPError:
                        pass  # the server is gone

            threads = [threading.Thread(target=keep_stepping, args=(w["world_id"],)) for w in worlds]
            for t in threads:
                t.start()
            threading.Event().wait(0.5)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    for t in threads:
        t.join(30)

    with running_server(data, tmp_path / "second.log") as (_, url):
        with httpx.Client(base_url=url, timeout=60) as http:
            after = http.get("/v1/learner/buffer").json()
            assert http.get("/v1/learner/models").json()["active"] == model
    assert after["size"] >= acknowledged["size"]
    for key in ("by_reason", "by_scene"):
        for name, count in acknowledged[key].items():
            assert after[key].get(name, 0) >= count, (key, name)


def test_a_long_step_blocks_neither_other_worlds_nor_shows_half_a_step(tmp_path):
    with running_server(tmp_path / "data", tmp_path / "server.log") as (_, url):
        with httpx.Client(base_url=url, timeout=120) as http:
            long_world = http.post("/v1/worlds", json={"scene": "pyramid_20", "solver": "analytic"}).json()
            other = http.post("/v1/worlds", json={"scene": "single_box", "solver": "analytic"}).json()
            done = threading.Event()
            result = {}

            def long_request():
                result["r"] = httpx.post(f"{url}/v1/worlds/{long_world['world_id']}/step",
                                         json={"steps": 2500}, timeout=300)
                done.set()

            thread = threading.Thread(target=long_request)
            thread.start()
            # The list reads step counts without waiting for worlds' locks: it shows the long
            # request under way.
            while not done.is_set():
                listed = {w["world_id"]: w["step"] for w in http.get("/v1/worlds").json()["worlds"]}
                if listed[long_world["world_id"]] > 0:
                    break
            assert not done.is_set(), "the long request finished before it could be observed"
            served = [http.post(f"/v1/worlds/{other['world_id']}/step", json={"steps": 1}).status_code
                      for _ in range(20)]
            other_done_first = not done.is_set()
            seen = http.get(f"/v1/worlds/{long_world['world_id']}").json()["step"]  # waits for the lock
            thread.join()
    assert served == [200] * 20
    assert other_done_first, "the other world waited for the long request"
    assert seen == 2500  # the world's lock: a GET never sees the middle of a request
    assert result["r"].status_code == 200 and result["r"].json()["step"] == 2500


def test_bench_service_runs_end_to_end(tmp_path):
    # A smoke run of `hybrid-impulse bench service` (tiny load); its numbers are for the command.
    from cli.main import main

    out = tmp_path / "bench.json"
    assert main(["bench", "service", "--clients", "2", "--duration", "0.5", "--repeats", "1",
                 "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["load"]["requests"] > 0 and result["load"]["errors"] == 0
    overhead = result["overhead"]
    assert overhead["http_ms"] > 0 and overhead["direct_ms"] > 0 and overhead["healthz_ms"] > 0
    assert len(overhead["pair_overhead_quartiles"]) == 3 and overhead["server_step_ms"] > 0
    mixed = result["mixed"]
    assert [row["step_workers"] for row in mixed] == [1, 2]
    for row in mixed:
        assert row["errors"] == 0 and row["requests"] > 0 and row["heavy_requests"] > 0
        assert row["small_p99_ms"] > 0 and row["healthz_p99_ms"] > 0 and row["heavy_steps_per_s"] > 0
