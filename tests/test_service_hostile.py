"""The service under heavy scenes, hostile pages and oversized bodies, over a real server process.

The responsiveness bounds (1 s for /healthz beside the heaviest admitted step, 5 s for a small
create-and-step beside 8 maximal steps) are the generous ones the service promises; how fast it
really is lives in `hybrid-impulse bench service`.
"""
import threading
import time
import urllib.error
import urllib.request

import httpx
import pytest

from engine import World
from engine.catalog import scene_dict
from engine.scene import scene_from_dict
from server_process import running_server
from service.admission import candidate_pairs, passes_per_step
from service.settings import Settings

# A request budget that keeps each maximal step to a few seconds on a shared 2-core machine.
REQUEST_WORK = 10_000_000
JSON = {"content-type": "application/json"}


def heaviest_admitted_spec():
    """Overlapping boxes (nearly every pair touches) with enough iterations to sit just under the
    default per-step budget: the heaviest single step the server lets in."""
    spec = scene_dict("overlap", {"percent": 99, "columns": 11, "rows": 12})
    spec["iterations"] = 50
    world = World(scene_from_dict(spec))
    defaults = Settings()
    work = candidate_pairs(world, 10**9) * passes_per_step(world)
    assert 0.8 * defaults.max_step_work < work <= defaults.max_step_work
    return spec


def sustained_spec():
    """A 40-row pyramid at the most iterations a scene may ask for: it settles into about 1400
    touching pairs and stays there, so a long request runs into the per-request work budget."""
    spec = scene_dict("pyramid_40")
    spec["iterations"] = 100
    return spec


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile")
    with running_server(root / "data", root / "server.log", "--max-request-work", str(REQUEST_WORK)) as (_, url):
        yield url


def test_quadratic_scene_is_refused_naming_the_budget(server):
    with httpx.Client(base_url=server, timeout=60) as http:
        r = http.post("/v1/worlds", json={"scene": "overlap", "params": {"percent": 99, "columns": 44, "rows": 45},
                                          "solver": "analytic"})
        assert r.status_code == 422, r.text
        body = r.json()
        assert body["error"] == "over_budget" and body["field"] == "scene"
        assert "max_pairs" in body["detail"] and "HYBRID_IMPULSE_MAX_PAIRS" in body["detail"]
        # Within the pairs but not the passes: iterations multiply the work of every pair.
        spec = heaviest_admitted_spec()
        spec["iterations"] = 100
        r = http.post("/v1/worlds", json={"spec": spec, "solver": "analytic"})
        assert r.status_code == 422 and r.json()["error"] == "over_budget" and "max_step_work" in r.json()["detail"]
        assert http.get("/healthz").status_code == 200


def _maximal_step(url, spec, results, started):
    with httpx.Client(base_url=url, timeout=300) as http:
        world = http.post("/v1/worlds", json={"spec": spec, "solver": "analytic"}).json()
        started.release()
        try:
            r = http.post(f"/v1/worlds/{world['world_id']}/step", json={"steps": 10_000})
            results.append(r.json())
        except httpx.HTTPError as exc:  # the server shutting down at the end of the test
            results.append(exc)


def test_healthz_answers_within_a_second_beside_the_heaviest_step(server):
    results, started = [], threading.Semaphore(0)
    workers = [threading.Thread(target=_maximal_step, args=(server, spec, results, started))
               for spec in (heaviest_admitted_spec(), sustained_spec())]
    for w in workers:
        w.start()
    for _ in workers:
        started.acquire()
    waits = []
    with httpx.Client(base_url=server, timeout=10) as http:
        while any(w.is_alive() for w in workers) and len(waits) < 100:
            start = time.perf_counter()
            assert http.get("/healthz").status_code == 200
            waits.append(time.perf_counter() - start)
            time.sleep(0.02)
    for w in workers:
        w.join()
    assert len(waits) > 5 and max(waits) < 1.0, waits
    sustained = [r for r in results if r["truncated"]]
    assert len(sustained) == 1 and sustained[0]["truncated_reason"] == "request_work"
    body = sustained[0]
    assert body["step"] == body["stats"]["steps"] < 10_000 and body["stats"]["work"] >= REQUEST_WORK


def test_small_requests_and_cheap_routes_answer_beside_eight_maximal_steps(server):
    spec = sustained_spec()
    results, started = [], threading.Semaphore(0)
    workers = [threading.Thread(target=_maximal_step, args=(server, spec, results, started)) for _ in range(8)]
    for w in workers:
        w.start()
    for _ in workers:
        started.acquire()
    time.sleep(0.5)  # all eight under way
    timings = {}
    with httpx.Client(base_url=server, timeout=30) as http:
        start = time.perf_counter()
        world = http.post("/v1/worlds", json={"scene": "bomb_box_0", "solver": "analytic"})
        stepped = http.post(f"/v1/worlds/{world.json()['world_id']}/step", json={"steps": 10})
        timings["create and step"] = time.perf_counter() - start
        assert world.status_code == 201 and stepped.status_code == 200 and stepped.json()["step"] == 10
        for path in ("/healthz", "/v1/scenes/pyramid_11", "/v1/learner/models", "/v1/learner/buffer", "/v1/worlds",
                     "/metrics"):
            start = time.perf_counter()
            assert http.get(path).status_code == 200, path
            timings[path] = time.perf_counter() - start
        still_running = sum(w.is_alive() for w in workers)
    for w in workers:
        w.join()
    assert still_running >= 1, "the maximal steps ended before the small requests were measured"
    assert timings["create and step"] < 5.0, timings
    assert all(t < 5.0 for t in timings.values()), timings
    assert all(isinstance(r, dict) and r["truncated"] for r in results)


def test_foreign_origins_hosts_and_non_json_posts_are_refused(server):
    port = server.rsplit(":", 1)[1]
    with httpx.Client(base_url=server, timeout=30) as http:
        evil = {"origin": "http://evil.example"}
        r = http.post("/v1/learner/train", content=b"{}", headers={**JSON, **evil})
        assert r.status_code == 403 and r.json()["field"] == "origin"
        r = http.post("/v1/learner/train", content=b"seed=1", headers={"content-type": "text/plain"})
        assert r.status_code == 415 and r.json()["field"] == "content-type"
        r = http.post("/v1/learner/models/x/activate", content=b"a=b",
                      headers={"content-type": "application/x-www-form-urlencoded"})
        assert r.status_code == 415
        assert http.post("/v1/learner/train", headers={"sec-fetch-site": "cross-site", **JSON}).status_code == 403
        # A rebound DNS name reaches the loopback port with its own Host.
        for path in ("/healthz", "/v1/worlds"):
            r = http.get(path, headers={"host": f"evil.example:{port}"})
            assert r.status_code == 400 and r.json()["error"] == "untrusted_host"
        # The server's own pages and plain clients are served.
        own = {"origin": f"http://127.0.0.1:{port}", **JSON}
        world = http.post("/v1/worlds", json={"scene": "single_box", "solver": "analytic"}, headers=own)
        assert world.status_code == 201
        assert http.get("/healthz", headers={"host": f"localhost:{port}"}).status_code == 200
        assert http.delete(world.headers["location"], headers={"origin": "http://evil.example"}).status_code == 403
        assert http.delete(world.headers["location"]).status_code == 204


def test_a_13_mb_body_gets_its_413_in_urllib_and_httpx(server):
    big = b'{"scene": "' + b"x" * 13_000_000 + b'"}'
    request = urllib.request.Request(f"{server}/v1/worlds", data=big, headers=JSON, method="POST")
    for _ in range(3):
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(request, timeout=60)
        assert refused.value.code == 413
        assert b"body_too_large" in refused.value.read()
    for _ in range(3):
        r = httpx.post(f"{server}/v1/worlds", content=big, headers=JSON, timeout=60)
        assert r.status_code == 413 and r.json()["field"] == "body"

    def chunks():  # no Content-Length: refused while it streams, then drained
        for _ in range(13):
            yield b" " * 1_000_000

    r = httpx.post(f"{server}/v1/worlds", content=chunks(), headers=JSON, timeout=60)
    assert r.status_code == 413
    assert httpx.get(f"{server}/healthz").status_code == 200


def test_a_client_that_hangs_up_frees_its_step(tmp_path):
    # A work budget past the request's 10,000 steps, so that only the hang-up can end it early,
    # however fast the engine steps (10,000 steps of this scene take far longer than the client waits).
    work = 10_000 * 1400 * 100 * 2
    with running_server(tmp_path / "data", tmp_path / "server.log", "--max-request-work", str(work)) as (_, url):
        with httpx.Client(base_url=url, timeout=60) as http:
            world = http.post("/v1/worlds", json={"spec": sustained_spec(), "solver": "analytic"}).json()
            step_url = f"{url}/v1/worlds/{world['world_id']}/step"
            with pytest.raises(httpx.TimeoutException):
                httpx.post(step_url, json={"steps": 10_000}, timeout=1.0)
            start = time.perf_counter()
            seen = http.get(f"/v1/worlds/{world['world_id']}").json()  # waits for the world's request to end
            waited = time.perf_counter() - start
            later = http.get(f"/v1/worlds/{world['world_id']}").json()
    assert waited < 3.0 and later["step"] == seen["step"]
    assert 0 < seen["step"] < 10_000
