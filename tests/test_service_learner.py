"""The service on the real learner (learner.registry, .buffer, .solvers, .retrain): the shipped
model installed on first start, hybrid worlds deferring into the SQLite buffer, retraining in
a child process through the API, and the active model surviving a restart."""
import time

import httpx
import pytest
from fastapi.testclient import TestClient

pytest.importorskip("learner.retrain", reason="needs the learner package (learner/retrain.py and friends)")

from server_process import running_server  # noqa: E402
from service_helpers import JSON, metric  # noqa: E402
from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with TestClient(create_app(Settings(data_dir=tmp_path_factory.mktemp("data"))), base_url="http://127.0.0.1") as c:
        yield c


def test_first_start_installs_and_activates_the_shipped_model(client):
    ready = client.get("/readyz").json()
    assert ready["ready"] is True and ready["model_version"]
    models = client.get("/v1/learner/models").json()
    assert models["active"] == ready["model_version"]
    assert models["active"] in {v["version"] for v in models["versions"]}
    assert client.post("/v1/learner/models/no-such-version/activate", headers=JSON).status_code == 404


def test_hybrid_world_learns_defers_and_fills_the_buffer(client):
    before = client.get("/v1/learner/buffer").json()["size"]
    world = client.post("/v1/worlds", json={"scene": "bomb_stack_0"}).json()
    assert world["solver"] == "hybrid" and world["model_version"] == client.get("/readyz").json()["model_version"]
    stats = client.post(f"/v1/worlds/{world['world_id']}/step", json={"steps": 90}).json()["stats"]
    assert stats["learned"] + stats["converged"] + stats["deferred"] == stats["arbiters"] > 0
    assert stats["converged"] > 0 and sum(stats["deferral_reasons"].values()) == stats["deferred"]
    buffer = client.get("/v1/learner/buffer").json()
    if stats["deferred"]:
        assert buffer["size"] > before and buffer["by_scene"].get("bomb_stack_0", 0) > 0
    assert buffer["cases_per_second"] == 64 and "out of the model's domain first" in buffer["policy"]
    metrics = client.get("/metrics").text
    assert metric(metrics, "hybrid_impulse_buffer_cases") == buffer["size"]
    assert metric(metrics, "hybrid_impulse_buffer_cases_per_second") == 64
    assert metric(metrics, "hybrid_impulse_arbiters_learned_total", solver="hybrid") == stats["learned"]
    assert metric(metrics, "hybrid_impulse_arbiters_converged_total", solver="hybrid") == stats["converged"]


def test_hybrid_reset_repeats_bit_for_bit(client):
    world = client.post("/v1/worlds", json={"scene": "bomb_box_25"}).json()
    url = f"/v1/worlds/{world['world_id']}"
    first = [client.post(f"{url}/step", json={"steps": 15}).json() for _ in range(4)]
    client.post(f"{url}/reset", headers=JSON)
    again = [client.post(f"{url}/step", json={"steps": 15}).json() for _ in range(4)]
    assert [f["state"] for f in first] == [a["state"] for a in again]
    assert [f["stats"]["learned"] for f in first] == [a["stats"]["learned"] for a in again]


def _grippy_stack(x):
    """Scenario 2 at friction 0.7, a family the shipped model never saw (it learned from 0.2)."""
    from engine.catalog import scene_dict

    spec = scene_dict("bomb_stack", {"x": x})
    for body in spec["bodies"]:
        body["friction"] = 0.7
    return spec


def _out_of_domain(http, x, steps=90):
    world = http.post("/v1/worlds", json={"spec": _grippy_stack(x)}).json()
    stats = http.post(f"/v1/worlds/{world['world_id']}/step", json={"steps": steps}).json()["stats"]
    return stats["deferral_reasons"]["out_of_domain"], world["model_version"]


def test_retraining_through_the_api_and_the_active_model_after_restart(tmp_path):
    """An unseen family over HTTP: its worlds fill the buffer with out-of-domain cases, a retrain
    promotes a model for which a held-out launch of the family is in domain, and the active
    model survives a restart."""
    data = tmp_path / "data"
    with running_server(data, tmp_path / "first.log") as (_, url):
        with httpx.Client(base_url=url, timeout=60) as http:
            before, champion = _out_of_domain(http, 1.25)
            assert before > 0
            world = http.post("/v1/worlds", json={"spec": _grippy_stack(-2.5)}).json()
            for _ in range(3):
                http.post(f"/v1/worlds/{world['world_id']}/step", json={"steps": 60}).raise_for_status()
            assert http.get("/v1/learner/models").json()["active"] == champion
            accepted = http.post("/v1/learner/train", json={"seed": 1})
            assert accepted.status_code == 202
            assert http.post("/v1/learner/train", headers=JSON).status_code == 409
            # Stepping goes on while the model trains in its own process.
            assert http.post(f"/v1/worlds/{world['world_id']}/step", json={"steps": 5}).status_code == 200
            deadline = time.monotonic() + 240
            stages = set()
            while (job := http.get(accepted.json()["status_url"]).json())["state"] in ("queued", "running"):
                assert time.monotonic() < deadline, "training took over 4 minutes"
                stages.add(job["stage"])
                time.sleep(0.2)
            assert job["state"] == "succeeded", (job["error"], job["metrics"])
            assert job["metrics"] and job["model_version"] and job["progress"] == 1.0
            assert stages - {None}, "retrain's progress reached the job"
            active = http.get("/v1/learner/models").json()["active"]
            assert active == job["model_version"] != champion
            after, version = _out_of_domain(http, 1.25)
            assert version == active and after < 0.5 * before
    with running_server(data, tmp_path / "second.log") as (_, url):
        assert httpx.get(f"{url}/v1/learner/models", timeout=60).json()["active"] == active


def test_a_soft_step_world_is_the_analytic_soft_step_deferred_whole(tmp_path):
    """soft-step has no learned solver (retired): a hybrid soft-step world steps as the analytic
    soft-step does, every arbiter solve of every substep deferred for method_mismatch."""
    from fastapi.testclient import TestClient

    from engine.catalog import scene_dict
    from service.app import create_app
    from service.settings import Settings

    spec = scene_dict("bomb_box", {"x": 1.0})
    spec["solver"] = {"method": "soft-step"}
    with TestClient(create_app(Settings(data_dir=tmp_path / "data")), base_url="http://127.0.0.1") as client:
        created = client.post("/v1/worlds", json={"spec": spec, "solver": "hybrid"})
        analytic = client.post("/v1/worlds", json={"spec": spec, "solver": "analytic"})
        assert created.status_code == analytic.status_code == 201, created.text
        stepped = client.post(f"/v1/worlds/{created.json()['world_id']}/step", json={"steps": 60}).json()
        plain = client.post(f"/v1/worlds/{analytic.json()['world_id']}/step", json={"steps": 60}).json()
        assert stepped["stats"]["learned"] == stepped["stats"]["converged"] == 0
        assert stepped["stats"]["deferral_reasons"]["method_mismatch"] == stepped["stats"]["deferred"] > 0
        assert stepped["state"] == plain["state"]
        learned = client.post("/v1/worlds", json={"spec": spec, "solver": "learned"})
        assert learned.status_code == 422 and learned.json()["field"] == "solver"


def test_a_world_picks_its_model_by_k(tmp_path):
    """`model_k` picks the registered model with that many passes before the network; the model
    list shows each model's K; a K nobody registered is a 422 naming the field."""
    import json
    import shutil

    from learner.defaults import default_model_dir
    from learner.model import load_model
    from learner.registry import ModelRegistry

    registry = ModelRegistry(tmp_path / "data" / "models")
    registry.ensure_default()
    # The shipped weights with K = 4 cheap passes before them: a model of another K.
    other = tmp_path / "k4"
    shutil.copytree(default_model_dir(), other)
    info = json.loads((other / "model.json").read_text())
    info["features"]["k_iterations"] = 4
    (other / "model.json").write_text(json.dumps(info))
    k4 = registry.register(load_model(other))
    with TestClient(create_app(Settings(data_dir=tmp_path / "data")), base_url="http://127.0.0.1") as client:
        listed = {v["version"]: v["k_iterations"] for v in client.get("/v1/learner/models").json()["versions"]}
        assert listed[k4] == 4 and 8 in listed.values()
        default = client.post("/v1/worlds", json={"scene": "bomb_stack_0"}).json()
        assert default["model_version"] != k4
        picked = client.post("/v1/worlds", json={"scene": "bomb_stack_0", "model_k": 4})
        assert picked.status_code == 201, picked.text
        assert picked.json()["model_version"] == k4
        stats = client.post(f"/v1/worlds/{picked.json()['world_id']}/step", json={"steps": 30}).json()["stats"]
        assert stats["learned"] + stats["converged"] + stats["deferred"] == stats["arbiters"] > 0
        for body, field in (({"scene": "bomb_stack_0", "model_k": 3}, "model_k"),
                            ({"scene": "bomb_stack_0", "model_k": 11}, "model_k"),
                            ({"scene": "bomb_stack_0", "model_k": "4"}, "model_k"),
                            ({"scene": "bomb_stack_0", "solver": "analytic", "model_k": 4}, "model_k")):
            refused = client.post("/v1/worlds", json=body)
            assert refused.status_code == 422 and refused.json()["field"] == field, (body, refused.text)
