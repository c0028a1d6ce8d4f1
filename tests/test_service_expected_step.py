"""`expected_step` on step requests and batch items: a retried request, whose first try was
stepped, is a 409 naming the field and the world's step, and steps nothing twice."""
import pytest

from service_helpers import service_client


@pytest.fixture
def client(tmp_path):
    with service_client(tmp_path) as c:
        yield c


def test_a_retried_step_is_refused_and_the_world_steps_once(client):
    world = client.post("/v1/worlds", json={"scene": "bomb_box", "solver": "analytic"}).json()["world_id"]
    first = client.post(f"/v1/worlds/{world}/step", json={"steps": 3, "expected_step": 0})
    assert first.status_code == 200 and first.json()["step"] == 3
    retried = client.post(f"/v1/worlds/{world}/step", json={"steps": 3, "expected_step": 0})
    assert retried.status_code == 409
    body = retried.json()
    assert (body["error"], body["field"], body["world_id"], body["step"]) == ("step_mismatch", "expected_step", world, 3)
    assert client.get(f"/v1/worlds/{world}").json()["step"] == 3
    assert client.post(f"/v1/worlds/{world}/step", json={"steps": 2, "expected_step": 3}).json()["step"] == 5
    assert client.post(f"/v1/worlds/{world}/step", json={"steps": 1}).json()["step"] == 6  # optional


@pytest.mark.parametrize("value", [-1, "3", 1.5, True])
def test_a_bad_expected_step_is_a_422_naming_it(client, value):
    world = client.post("/v1/worlds", json={"scene": "bomb_box", "solver": "analytic"}).json()["world_id"]
    r = client.post(f"/v1/worlds/{world}/step", json={"expected_step": value})
    assert r.status_code == 422 and r.json()["field"] == "expected_step"
    assert client.get(f"/v1/worlds/{world}").json()["step"] == 0


def test_a_batch_item_at_another_step_fails_alone(client):
    worlds = client.post("/v1/worlds", json={"scene": "bomb_box", "solver": "analytic", "copies": 3}).json()["world_ids"]
    client.post(f"/v1/worlds/{worlds[1]}/step", json={"steps": 4})
    items = [{"world_id": w, "steps": 2, "expected_step": 0} for w in worlds]
    results = client.post("/v1/batch/step", json={"items": items}).json()["results"]
    assert [r["status"] for r in results] == [200, 409, 200]
    error = results[1]["error"]
    assert (error["error"], error["field"], error["step"]) == ("step_mismatch", "items[1].expected_step", 4)
    assert [client.get(f"/v1/worlds/{w}").json()["step"] for w in worlds] == [2, 4, 2]
