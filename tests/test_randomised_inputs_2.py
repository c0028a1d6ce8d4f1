"""Findings of the second seeded robustness audit (docs/notes/2026-12-17-session-13-robustness.md):
each test is an input, a data directory or an interleaving that once gave a 500, a service that
would not start, or lost or corrupted something, checked against the real app, the real
learner or the real server process."""
import pytest

from service_helpers import post_json, service_client


@pytest.mark.parametrize("raw, url, field", [
    # A refused number in the copy json drops: the parser noted it, then could not find it.
    (b'{"steps": NaN, "steps": 1}', "step", "steps"),
    (b'{"steps": 1e999, "steps": 2}', "step", "steps"),
    (b'{"scene": "single_box", "solver": "analytic", "params": {"x": Infinity, "x": 1}}', "create", "params.x"),
    # Finite, but which one was meant is a guess: json silently kept the last.
    (b'{"steps": 3, "steps": 5000}', "step", "steps"),
    (b'{"spec": {"bodies": [{"size": [1, 1], "mass": 1, "mass": null}]}, "solver": "analytic"}', "create",
     "spec.bodies[0].mass"),
])
def test_a_key_given_twice_is_a_422_naming_it(tmp_path, raw, url, field):
    with service_client(tmp_path) as client:
        world = client.post("/v1/worlds", json={"scene": "single_box", "solver": "analytic"}).json()["world_id"]
        r = post_json(client, f"/v1/worlds/{world}/step" if url == "step" else "/v1/worlds", raw)
        assert r.status_code == 422, r.text
        assert r.json()["field"] == field and r.json()["errors"][0]["type"] == "duplicate_key"
        assert client.get(f"/v1/worlds/{world}").json()["step"] == 0
        assert len(client.get("/v1/worlds").json()["worlds"]) == 1
