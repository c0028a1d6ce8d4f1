"""POST /v1/batch/step: many worlds in one request, each item answered as its own step request
would be (bit for bit), one item's error failing no other, the whole batch within one request's
budgets; a 10 000-item batch is refused and never stalls /healthz."""
import threading

import httpx
import msgpack
import pytest

from server_process import running_server
from service_helpers import service_client

BOMB = [{"body": 2, "impulse": [40.0, 0.0], "point": [0.0, 15.5]}]


@pytest.fixture
def client(tmp_path):
    with service_client(tmp_path) as c:
        yield c


def worlds(client, n, scene="bomb_box", solver="analytic"):
    made = client.post("/v1/worlds", json={"scene": scene, "solver": solver, "copies": n})
    assert made.status_code == 201, made.text
    return made.json()["world_ids"]


def test_a_batch_answers_each_item_as_its_single_request_would(client):
    batched, single = worlds(client, 4, solver="hybrid"), worlds(client, 4, solver="hybrid")
    plans = [(5, None), (12, BOMB), (1, None), (30, [{"body": 2, "force": [0.0, 500.0], "torque": 3.0}])]
    for _ in range(2):
        items = [{"world_id": w, "steps": steps, **({"actions": a} if a else {})} for w, (steps, a) in zip(batched, plans)]
        r = client.post("/v1/batch/step", json={"items": items})
        assert r.status_code == 200, r.text
        results = r.json()["results"]
        for w, (steps, actions), result in zip(single, plans, results):
            alone = client.post(f"/v1/worlds/{w}/step", json={"steps": steps, **({"actions": actions} if actions else {})})
            want = alone.json()
            assert result["status"] == 200 and result["error"] is None
            got = result["result"]
            assert (got["step"], got["state"], got["state_hash"]) == (want["step"], want["state"], want["state_hash"])
            assert {**got["stats"], "elapsed_ms": 0} == {**want["stats"], "elapsed_ms": 0}
        assert r.json()["work"] == sum(x["result"]["stats"]["work"] for x in results)


def test_one_items_error_fails_no_other_and_changes_nothing(client):
    good, other, blown = worlds(client, 3)
    spec = {"bodies": [{"size": [1, 1], "mass": 1, "velocity": [1.79e308, 0]}], "gravity": [1e308, 0]}
    blown = client.post("/v1/worlds", json={"spec": spec, "solver": "analytic"}).json()["world_id"]
    client.post(f"/v1/worlds/{blown}/step", json={"steps": 2})
    before = client.get(f"/v1/worlds/{other}").json()
    items = [{"world_id": good, "steps": 10},
             {"world_id": "no-such-world"},
             {"world_id": other, "steps": 3, "actions": [{"body": 0, "impulse": [1.0, 0.0]}]},  # the ground
             {"world_id": good, "steps": 1},
             {"world_id": other, "steps": 100_000},
             {"world_id": blown}]
    r = client.post("/v1/batch/step", json={"items": items})
    assert r.status_code == 200, r.text
    got = [(x["status"], x["error"] and x["error"]["field"], x["error"] and x["error"]["error"]) for x in r.json()["results"]]
    assert got == [(200, None, None), (404, "items[1].world_id", "not_found"),
                   (422, "items[2].actions[0].body", "invalid_action"), (422, "items[3].world_id", "validation_error"),
                   (422, "items[4].steps", "validation_error"), (409, None, "non_finite_state")]
    assert r.json()["results"][0]["result"]["step"] == 10
    assert client.get(f"/v1/worlds/{other}").json() == before


def test_a_batch_shares_one_requests_work_budget(tmp_path):
    with service_client(tmp_path, max_request_work=3000) as c:
        ids = worlds(c, 3, scene="pyramid_8")
        r = c.post("/v1/batch/step", json={"items": [{"world_id": w, "steps": 500} for w in ids]}).json()
        results = [x["result"] for x in r["results"]]
        assert all(x["truncated"] and x["truncated_reason"] == "request_work" for x in results)
        # In lockstep: the worlds got the same steps (give or take the round under way), and the
        # batch spent its one budget, not three.
        steps = [x["stats"]["steps"] for x in results]
        assert max(steps) - min(steps) <= 1 and 0 < sum(steps) < 1500
        assert 3000 <= r["work"] < 3000 + 3 * max(x["stats"]["work"] // x["stats"]["steps"] for x in results)


@pytest.mark.parametrize("items, field", [([], "items"), ([{"steps": 1}], "items[0].world_id"),
                                          ([{"world_id": "x", "steps": 0}], "items[0].steps"),
                                          ([{"world_id": "x", "colour": 1}], "items[0].colour")])
def test_malformed_batches_are_a_422_naming_the_field(client, items, field):
    r = client.post("/v1/batch/step", json={"items": items})
    assert r.status_code == 422 and r.json()["field"] == field, r.text


def test_more_items_than_the_server_allows_are_refused(tmp_path):
    with service_client(tmp_path, max_batch_items=4) as c:
        ids = worlds(c, 5)
        r = c.post("/v1/batch/step", json={"items": [{"world_id": w} for w in ids]})
        assert r.status_code == 422 and r.json()["field"] == "items" and "at most 4" in r.json()["detail"]
        assert all(c.get(f"/v1/worlds/{w}").json()["step"] == 0 for w in ids)


def test_batch_answers_in_msgpack(client):
    ids = worlds(client, 2)
    r = client.post("/v1/batch/step", json={"items": [{"world_id": w, "steps": 3} for w in ids]},
                    headers={"accept": "application/msgpack"})
    body = msgpack.unpackb(r.content)
    assert r.headers["content-type"] == "application/msgpack"
    assert [x["result"]["state"]["shape"] for x in body["results"]] == [[3, 6], [3, 6]]
    assert body["results"][0]["result"]["state"]["data"] == body["results"][1]["result"]["state"]["data"]


def test_ten_thousand_tiny_items_are_refused_and_healthz_keeps_answering(tmp_path):
    with running_server(tmp_path / "data", tmp_path / "server.log") as (_, url):
        with httpx.Client(base_url=url, timeout=120) as http:
            ids = http.post("/v1/worlds", json={"scene": "single_box", "solver": "analytic", "copies": 200}).json()
            ids = ids["world_ids"]
            answers, done = [], threading.Event()

            def poll():
                with httpx.Client(base_url=url, timeout=30) as probe:
                    while not done.is_set():
                        answers.append(probe.get("/healthz").status_code)

            poller = threading.Thread(target=poll)
            poller.start()
            try:
                huge = http.post("/v1/batch/step", json={"items": [{"world_id": ids[i % 200]} for i in range(10_000)]})
                # The most the server takes (max_batch_items, 256), each world once, 50 steps: bounded by
                # the budgets, in slices, while /healthz answers.
                bounded = http.post("/v1/batch/step", json={"items": [{"world_id": w, "steps": 50} for w in ids]})
            finally:
                done.set()
                poller.join()
    assert huge.status_code == 422 and huge.json()["field"] == "items"
    assert bounded.status_code == 200 and all(x["status"] == 200 for x in bounded.json()["results"])
    assert answers and set(answers) == {200}


def test_bench_worlds_runs_end_to_end(tmp_path):
    # A smoke run of `hybrid-impulse bench worlds` (tiny sizes); its numbers are for the command.
    import json

    from cli.main import main

    out = tmp_path / "worlds.json"
    assert main(["bench", "worlds", "--worlds", "4", "--repeats", "1", "--snapshot-scene", "pyramid_5",
                 "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    batch, snap = result["batch"], result["snapshot"]
    assert batch["worlds"] == 4 and batch["separate_ms"] > 0 and batch["batch_json_ms"] > 0
    assert batch["batch_over_separate"] > 0 and batch["batch_msgpack_world_steps_per_s"] > 0
    assert snap["bodies"] == 16 and snap["json_bytes"] > snap["msgpack_bytes"] > 0
    assert all(snap[f"{name}_ms"] > 0 for name in ("take_write_json", "read_restore_msgpack", "http_restore",
                                                                 "http_restore_msgpack"))
