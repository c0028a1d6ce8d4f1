"""Every route through FastAPI's TestClient: shapes, status codes, limits, and the learner routes."""
import time

import numpy as np
import pytest

from engine import World, load_scene
from learner_doubles import ControlledTraining, MemoryRegistry, double_learner
from prometheus_client.parser import text_string_to_metric_families
from service_helpers import JSON, metric, service_client


@pytest.fixture
def client(tmp_path):
    with service_client(tmp_path) as c:
        yield c


def create(client, **body):
    body.setdefault("solver", "analytic")
    r = client.post("/v1/worlds", json=body)
    assert r.status_code == 201, r.text
    return r.json()


# ------------------------------------------------------------------ health and scenes


def test_healthz_and_readyz(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz")
    assert ready.status_code == 200
    assert ready.json()["ready"] is True and ready.json()["model_version"] == "m1"


def test_readyz_reports_no_model_and_the_world_limit(tmp_path):
    with service_client(tmp_path, double_learner(MemoryRegistry(versions=(), active=None)), max_worlds=1) as c:
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json()["reasons"] == ["no active model"]
        create(c, scene="single_box")
        assert any("world limit" in reason for reason in c.get("/readyz").json()["reasons"])


def test_scene_catalog_lists_every_builtin_and_serves_its_spec(client):
    names = [s["name"] for s in client.get("/v1/scenes").json()["scenes"]]
    assert {"pyramid", "bomb_box", "bomb_stack", "single_box"} <= set(names)
    spec = client.get("/v1/scenes/pyramid_11").json()
    assert load_scene(spec).to_dict() == load_scene("pyramid_11").to_dict()  # the served spec builds that scene
    assert len(spec["bodies"]) == 67


@pytest.mark.parametrize("name, status", [("no_such_scene", 404), ("pyramid_150", 422), ("pyramid_99999999", 422),
                                          ("pyramid.11", 422), ("etc_passwd", 404)])
def test_scene_lookup_refuses_unknown_oversized_and_pathlike_names(client, name, status):
    r = client.get(f"/v1/scenes/{name}")
    assert r.status_code == status, r.text
    assert r.json()["field"] == "name"


def test_scene_names_never_reach_the_filesystem(client, tmp_path):
    # A real scene file exists on disk; the service must not load it by path.
    path = tmp_path / "evil.json"
    path.write_text('{"bodies": [{"size": [1, 1], "mass": 1}]}')
    for name in (str(path), "../" * 8 + "etc/passwd", "evil", "evil.json"):
        r = client.post("/v1/worlds", json={"scene": name, "solver": "analytic"})
        assert r.status_code in (404, 422), (name, r.text)
        assert r.json()["field"] == "scene"


# ------------------------------------------------------------------ worlds


def test_create_world_from_catalog_name_with_params(client):
    r = client.post("/v1/worlds", json={"scene": "bomb_box", "params": {"x": -2.5}, "solver": "analytic"})
    assert r.status_code == 201
    body = r.json()
    assert r.headers["location"] == f"/v1/worlds/{body['world_id']}"
    assert body["step"] == 0 and body["time"] == 0 and body["solver"] == "analytic"
    assert body["model_version"] is None and body["finite"] is True and body["bodies"] == 3
    assert body["state"] == World(load_scene("bomb_box", {"x": -2.5})).state()
    assert body["scene"] == "bomb_box"


def test_create_world_from_inline_spec(client):
    spec = {"format": "impulse-scene/1", "name": "two", "bodies": [
        {"size": [10, 1], "mass": None, "position": [0, -0.5]}, {"size": [1, 1], "mass": 2, "position": [0, 2]}]}
    body = create(client, spec=spec)
    assert body["scene"] == "inline:two" and body["bodies"] == 2
    stepped = client.post(f"/v1/worlds/{body['world_id']}/step", json={"steps": 30}).json()
    world = World(load_scene(spec))
    world.step(30)
    assert stepped["state"] == world.state()


def test_default_solver_is_hybrid_with_the_active_model(client):
    r = client.post("/v1/worlds", json={"scene": "bomb_box"})
    assert r.status_code == 201
    assert r.json()["solver"] == "hybrid" and r.json()["model_version"] == "m1"


@pytest.mark.parametrize("body, field", [
    ({"scene": "bomb_box", "params": {"x": "far"}}, "params.x"),
    ({"scene": "bomb_box", "params": {"x": True}}, "params.x"),
    ({"scene": "bomb_box", "params": {"nope": 1}}, "params.nope"),
    ({"scene": "bomb_box", "params": {"x": 1e5}}, "params.x"),
    ({"scene": "pyramid", "params": {"rows": 2.5}}, "params.rows"),
    ({"spec": {"bodies": [{"size": [1, -1], "mass": 1}]}}, "spec.bodies[0].size[1]"),
    ({"spec": {"bodies": []}}, "spec.bodies"),
    ({"spec": {"bodies": [{"size": [1, 1]}], "dt": 0}}, "spec.dt"),
    ({"spec": {"bodies": [{"size": [1, 1]}], "wat": 0}}, "spec.wat"),
    ({"scene": "bomb_box", "solver": "quantum"}, "solver"),
    ({"scene": "bomb_box", "extra": 1}, "extra"),
    ({"scene": "bomb_box", "spec": {"bodies": []}}, "body"),
    ({}, "body"),
    ({"params": {"x": 1}, "spec": {"bodies": [{"size": [1, 1]}]}}, "body"),
])
def test_create_world_names_the_bad_field(client, body, field):
    body.setdefault("solver", "analytic")
    r = client.post("/v1/worlds", json=body)
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field, r.json()
    assert r.json()["detail"]


def test_body_and_world_limits(tmp_path):
    with service_client(tmp_path, max_bodies=10, max_worlds=2, max_steps=50) as c:
        r = c.post("/v1/worlds", json={"scene": "pyramid_11", "solver": "analytic"})
        assert r.status_code == 422 and r.json()["field"] == "scene" and "at most 10" in r.json()["detail"]
        spec = {"bodies": [{"size": [1, 1], "mass": 1, "position": [2 * i, 0]} for i in range(11)]}
        r = c.post("/v1/worlds", json={"spec": spec, "solver": "analytic"})
        assert r.status_code == 422 and r.json()["field"] == "spec.bodies"
        first = create(c, scene="single_box")
        create(c, scene="single_box")
        r = c.post("/v1/worlds", json={"scene": "single_box", "solver": "analytic"})
        assert r.status_code == 429 and r.json()["error"] == "too_many_worlds"
        r = c.post(f"/v1/worlds/{first['world_id']}/step", json={"steps": 51})
        assert r.status_code == 422 and r.json()["field"] == "steps"
        assert c.post(f"/v1/worlds/{first['world_id']}/step", json={"steps": 50}).status_code == 200


def test_idle_worlds_expire(tmp_path):
    with service_client(tmp_path, world_ttl_s=0.2) as c:
        world = create(c, scene="single_box")
        kept = create(c, scene="single_box")
        for _ in range(3):  # touching a world keeps it
            time.sleep(0.1)
            assert c.get(f"/v1/worlds/{kept['world_id']}").status_code == 200
        assert c.get(f"/v1/worlds/{world['world_id']}").status_code == 404
        assert [w["world_id"] for w in c.get("/v1/worlds").json()["worlds"]] == [kept["world_id"]]
        assert metric(c.get("/metrics").text, "hybrid_impulse_worlds_expired_total") == 1


def test_list_get_step_reset_delete(client):
    a = create(client, scene="bomb_box_-25")
    b = create(client, scene="single_box")
    listed = client.get("/v1/worlds").json()
    assert {w["world_id"] for w in listed["worlds"]} == {a["world_id"], b["world_id"]}
    assert "state" not in listed["worlds"][0] and listed["max_worlds"] == 256

    url = f"/v1/worlds/{a['world_id']}"
    stepped = client.post(f"{url}/step", json={"steps": 60})
    assert stepped.status_code == 200
    body = stepped.json()
    assert body["step"] == 60 and body["time"] == pytest.approx(1.0)
    stats = body["stats"]
    assert stats["steps"] == 60 and stats["arbiters"] > 0 and stats["contacts"] >= stats["arbiters"]
    assert stats["learned"] == 0 and stats["deferred"] == 0 and stats["deferral_reasons"] == {}
    assert stats["elapsed_ms"] > 0
    got = client.get(url).json()
    assert got["step"] == 60 and got["state"] == body["state"]

    assert client.post(f"{url}/step", headers=JSON).json()["step"] == 61  # no body: one step
    reset = client.post(f"{url}/reset", headers=JSON).json()
    assert reset["step"] == 0 and reset["state"] == a["state"]

    assert client.delete(url).status_code == 204
    for method, path in (("get", url), ("post", f"{url}/step"), ("post", f"{url}/reset"), ("delete", url)):
        r = getattr(client, method)(path, headers=JSON)
        assert r.status_code == 404, (method, path)
        assert r.json()["field"] == "world_id"


def test_reset_then_step_repeats_bit_for_bit(client):
    world = create(client, scene="bomb_stack_50", solver="hybrid")
    url = f"/v1/worlds/{world['world_id']}"
    first = [client.post(f"{url}/step", json={"steps": 7}).json()["state"] for _ in range(5)]
    client.post(f"{url}/reset", headers=JSON)
    again = [client.post(f"{url}/step", json={"steps": 7}).json()["state"] for _ in range(5)]
    assert first == again  # JSON floats round-trip exactly: equality here is bitwise


def test_hybrid_stats_and_buffer(client):
    world = create(client, scene="bomb_box_0", solver="hybrid")
    stats = client.post(f"/v1/worlds/{world['world_id']}/step", json={"steps": 90}).json()["stats"]
    assert stats["deferred"] == stats["arbiters"] > 0
    assert stats["deferral_reasons"] == {"uncertain": stats["deferred"]}
    summary = client.get("/v1/learner/buffer").json()
    assert {k: summary[k] for k in ("size", "by_reason", "by_scene")} == {
        "size": stats["deferred"], "by_reason": {"uncertain": stats["deferred"]}, "by_scene": {"bomb_box_0": stats["deferred"]}}
    assert summary["cases_per_second"] >= 0 and summary["policy"]
    metrics = client.get("/metrics").text
    assert metric(metrics, "hybrid_impulse_steps_total", solver="hybrid") == 90
    assert metric(metrics, "hybrid_impulse_arbiters_deferred_total", solver="hybrid", reason="uncertain") \
        == stats["deferred"]
    assert metric(metrics, "hybrid_impulse_buffer_cases") == stats["deferred"]


def test_learned_solver_without_a_model_is_a_conflict(tmp_path):
    with service_client(tmp_path, double_learner(MemoryRegistry(versions=(), active=None))) as c:
        r = c.post("/v1/worlds", json={"scene": "single_box", "solver": "learned"})
        assert r.status_code == 409 and r.json()["field"] == "solver"
        hybrid = c.post("/v1/worlds", json={"scene": "single_box", "solver": "hybrid"}).json()
        assert hybrid["model_version"] is None
        stats = c.post(f"/v1/worlds/{hybrid['world_id']}/step", json={"steps": 60}).json()["stats"]
        assert set(stats["deferral_reasons"]) == {"no_model"}


def test_a_world_that_blows_up_says_so_and_stays_inspectable(client):
    # Finite, but gravity pushes the velocity past the largest float in the first step.
    spec = {"bodies": [{"size": [1, 1], "mass": 1, "velocity": [1.79e308, 0]}], "gravity": [1e308, 0]}
    world = create(client, spec=spec)
    url = f"/v1/worlds/{world['world_id']}"
    r = client.post(f"{url}/step", json={"steps": 3})
    assert r.status_code == 200 and r.json()["finite"] is False
    assert None in r.json()["state"]["position"][0]  # JSON has no NaN or infinity: null
    again = client.post(f"{url}/step", json={"steps": 1})
    assert again.status_code == 409 and again.json()["error"] == "non_finite_state"
    inspected = client.get(url)
    assert inspected.status_code == 200 and inspected.json()["finite"] is False and inspected.json()["step"] == 3
    assert client.post(f"{url}/reset", headers=JSON).json()["finite"] is True


@pytest.mark.parametrize("scene, solver, contacts", [
    ("pyramid_11", "analytic", False), ("bomb_box_-25", "analytic", True), ("bomb_stack", "hybrid", True),
    ("bomb_stack", "hybrid", False)])
def test_step_bodies_are_exactly_the_schema(client, scene, solver, contacts):
    # The step route serialises its body itself (service/routes/worlds.py): it must stay WorldStepped.
    from service.schemas import WorldStepped

    world = create(client, scene=scene, solver=solver)
    r = client.post(f"/v1/worlds/{world['world_id']}/step", json={"steps": 20, "include_contacts": contacts})
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    body = r.json()
    assert WorldStepped.model_validate(body).model_dump(mode="json") == body
    assert (body["contact_points"] is not None) == contacts


def test_a_blown_up_world_with_contacts_still_answers_json(client):
    from service.schemas import WorldStepped

    spec = {"bodies": [{"size": [1, 1], "mass": 1, "position": [0, 0.4], "velocity": [1.79e308, 0]},
                       {"size": [4, 1], "position": [0, 0]}], "gravity": [1e308, 0]}
    world = create(client, spec=spec)
    r = client.post(f"/v1/worlds/{world['world_id']}/step", json={"steps": 1, "include_contacts": True})
    assert r.status_code == 200
    body = r.json()
    assert body["finite"] is False and WorldStepped.model_validate(body).model_dump(mode="json") == body


# ------------------------------------------------------------------ learner


def test_models_list_and_activate(client):
    client.learner.registry.register("m0")
    r = client.get("/v1/learner/models").json()
    assert r["active"] == "m1" and {v["version"] for v in r["versions"]} == {"m0", "m1"}
    assert client.post("/v1/learner/models/m0/activate", headers=JSON).json() == {"active": "m0"}
    assert client.get("/v1/learner/models").json()["active"] == "m0"
    world = client.post("/v1/worlds", json={"scene": "single_box"}).json()
    assert world["model_version"] == "m0"
    assert metric(client.get("/metrics").text, "hybrid_impulse_active_model_info", version="m0") == 1
    for bad in ("nope", "..", "m1%2F..", "%2E%2E"):
        r = client.post(f"/v1/learner/models/{bad}/activate", headers=JSON)
        assert r.status_code == 404, (bad, r.text)
    assert client.get("/v1/learner/models").json()["active"] == "m0"


def _wait_for_job(client, url, states=("succeeded", "rejected", "failed")):
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        job = client.get(url).json()
        if job["state"] in states:
            return job
        time.sleep(0.02)
    raise AssertionError(f"job still {job['state']}")


def test_training_job_lifecycle_and_conflict(tmp_path):
    registry = MemoryRegistry()
    training = ControlledTraining(registry)
    with service_client(tmp_path, double_learner(registry, training)) as c:
        r = c.post("/v1/learner/train", json={"seed": 3})
        assert r.status_code == 202
        job_id, url = r.json()["job_id"], r.json()["status_url"]
        assert r.headers["location"] == url == f"/v1/learner/jobs/{job_id}"
        assert training.started.wait(5)
        running = c.get(url).json()
        assert running["state"] == "running" and running["progress"] == 0.5 and running["stage"] == "halfway"
        conflict = c.post("/v1/learner/train", headers=JSON)
        assert conflict.status_code == 409 and job_id in conflict.json()["detail"]

        # Stepping goes on while the job runs.
        world = c.post("/v1/worlds", json={"scene": "single_box"}).json()
        assert c.post(f"/v1/worlds/{world['world_id']}/step", json={"steps": 10}).status_code == 200

        training.release()
        job = _wait_for_job(c, url)
        assert job["state"] == "succeeded" and job["model_version"] == "m2" and job["seed"] == 3
        assert job["progress"] == 1.0
        assert job["metrics"] == {"prediction_rate": 0.5, "loss": None}  # NaN has no JSON form
        assert job["finished"] >= job["started"] >= job["created"]
        assert c.get("/v1/learner/models").json()["active"] == "m2"
        assert c.post("/v1/worlds", json={"scene": "single_box"}).json()["model_version"] == "m2"
        assert [j["job_id"] for j in c.get("/v1/learner/jobs").json()["jobs"]] == [job_id]
        assert metric(c.get("/metrics").text, "hybrid_impulse_training_jobs", state="succeeded") == 1
        assert c.get("/v1/learner/jobs/nope").status_code == 404


@pytest.mark.parametrize("outcome", ["rejected", "failed"])
def test_rejected_or_failed_training_keeps_the_active_model(tmp_path, outcome):
    registry = MemoryRegistry()
    training = ControlledTraining(registry, outcome)
    training.release()
    with service_client(tmp_path, double_learner(registry, training)) as c:
        url = c.post("/v1/learner/train", headers=JSON).json()["status_url"]
        job = _wait_for_job(c, url)
        assert job["state"] == outcome
        assert (job["error"] is not None) == (outcome == "failed")
        assert c.get("/v1/learner/models").json()["active"] == "m1"
        assert c.post("/v1/worlds", json={"scene": "single_box"}).json()["model_version"] == "m1"
        assert c.post("/v1/learner/train", headers=JSON).status_code == 202  # the next job may start


def test_learner_token_guards_mutating_routes_only(tmp_path, monkeypatch):
    monkeypatch.setenv("HYBRID_IMPULSE_LEARNER_TOKEN", "s3cret")
    from service.settings import Settings

    token = Settings.from_env().learner_token
    registry = MemoryRegistry(versions=("m1", "m0"))
    training = ControlledTraining(registry)
    training.release()
    with service_client(tmp_path, double_learner(registry, training), learner_token=token) as c:
        for headers in ({}, {"authorization": "Bearer wrong"}, {"authorization": "Basic czNjcmV0"}):
            for url in ("/v1/learner/train", "/v1/learner/models/m0/activate"):
                r = c.post(url, headers={**JSON, **headers})
                assert r.status_code in (401, 403), (url, headers, r.text)
        assert c.get("/v1/learner/models").json()["active"] == "m1"
        ok = {"authorization": "Bearer s3cret"}
        assert c.post("/v1/learner/models/m0/activate", headers={**JSON, **ok}).status_code == 200
        assert c.post("/v1/learner/train", headers={**JSON, **ok}).status_code == 202
        for url in ("/v1/learner/models", "/v1/learner/buffer", "/v1/learner/jobs"):
            assert c.get(url).status_code == 200


def test_learner_unavailable_serves_analytic_worlds(tmp_path):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.learning import LearnerUnavailable
    from service.settings import Settings

    def missing(_settings):
        raise LearnerUnavailable("the learner is not installed (test)")

    with TestClient(create_app(Settings(data_dir=tmp_path), open_learner=missing), base_url="http://127.0.0.1") as c:
        assert c.post("/v1/worlds", json={"scene": "single_box", "solver": "analytic"}).status_code == 201
        r = c.post("/v1/worlds", json={"scene": "single_box"})
        assert r.status_code == 503 and "not installed" in r.json()["detail"]
        assert c.get("/readyz").status_code == 503
        assert c.get("/v1/learner/buffer").status_code == 503
        assert c.get("/metrics").status_code == 200


def test_metrics_label_routes_by_template_never_by_world_id(client):
    world = create(client, scene="single_box")
    client.post(f"/v1/worlds/{world['world_id']}/step", json={"steps": 2})
    client.get("/v1/worlds/not-a-world")
    client.request("BREW", "/v1/worlds")
    text = client.get("/metrics").text
    assert world["world_id"] not in text and "not-a-world" not in text and "BREW" not in text
    assert metric(text, "hybrid_impulse_http_requests_total", method="POST", route="/v1/worlds/{world_id}/step",
                  status=200) == 1
    assert metric(text, "hybrid_impulse_steps_total", solver="analytic") == 2
    assert metric(text, "hybrid_impulse_worlds") == 1
    counts = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name.endswith("_bucket") and sample.labels.get("route", "").endswith("/step"):
                counts[sample.labels["le"]] = sample.value
    assert counts["+Inf"] == 1 and list(counts.values()) == sorted(counts.values())


def test_step_results_equal_the_engine_to_the_last_bit(client):
    world = create(client, scene="pyramid_11")
    direct = World(load_scene("pyramid_11"))
    for steps in (1, 5, 30):
        over_http = client.post(f"/v1/worlds/{world['world_id']}/step", json={"steps": steps}).json()
        direct.step(steps)
        assert np.array_equal(np.array(over_http["state"]["position"]), direct.pos)
        assert np.array_equal(np.array(over_http["state"]["rotation"]), direct.angle)
        assert over_http["contacts"] == direct.contact_count
