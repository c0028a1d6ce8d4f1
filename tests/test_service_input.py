"""Hostile request bodies, byte for byte: every one gets a 4xx naming the field, none a 500,
and none changes any world."""
import pytest

from service_helpers import post_json, service_client


@pytest.fixture
def client(tmp_path):
    with service_client(tmp_path, max_body_bytes=65536) as c:
        yield c


@pytest.fixture
def world(client):
    r = client.post("/v1/worlds", json={"scene": "bomb_box_-25", "solver": "analytic"})
    return r.json()


NON_FINITE = [b"NaN", b"Infinity", b"-Infinity", b"1e999", b"-1e999"]


@pytest.mark.parametrize("token", NON_FINITE)
def test_non_finite_numbers_in_step_request(client, world, token):
    r = post_json(client, f"/v1/worlds/{world['world_id']}/step", b'{"steps": ' + token + b"}")
    assert r.status_code == 422, r.text
    assert r.json()["field"] == "steps" and "finite" in r.json()["detail"]
    assert client.get(f"/v1/worlds/{world['world_id']}").json()["step"] == 0


@pytest.mark.parametrize("token", NON_FINITE)
def test_non_finite_numbers_deep_in_a_scene_spec(client, token):
    raw = (b'{"solver": "analytic", "spec": {"bodies": [{"size": [1, 1], "mass": 1},'
           b' {"size": [1, 1], "mass": 1, "position": [0, ' + token + b"]}]}}")
    r = post_json(client, "/v1/worlds", raw)
    assert r.status_code == 422, r.text
    assert r.json()["field"] == "spec.bodies[1].position[1]"
    assert client.get("/v1/worlds").json()["worlds"] == []


@pytest.mark.parametrize("token", NON_FINITE)
def test_non_finite_scene_params(client, token):
    r = post_json(client, "/v1/worlds", b'{"scene": "bomb_box", "solver": "analytic", "params": {"x": ' + token + b"}}")
    assert r.status_code == 422 and r.json()["field"] == "params.x"


@pytest.mark.parametrize("raw", [b'{"steps": 1', b'{"steps": ', b"{", b'{"steps": 1,}', b"\xff\xfe", b"[" * 100_000,
                                 b'{"steps": 1}{"steps": 2}', b'{"steps": ' + b"9" * 5000 + b"}", b"   "])
def test_malformed_json(client, world, raw):
    r = post_json(client, f"/v1/worlds/{world['world_id']}/step", raw)
    assert 400 <= r.status_code < 500, r.text
    assert r.json()["field"] in ("body", "steps"), r.json()
    assert client.get(f"/v1/worlds/{world['world_id']}").json()["step"] == 0


@pytest.mark.parametrize("depth", [900, 5000])
def test_deeply_nested_specs(client, depth):
    raw = b'{"solver": "analytic", "spec": {"bodies": ' + b"[" * depth + b"]" * depth + b"}}"
    r = post_json(client, "/v1/worlds", raw)
    assert r.status_code == 422, r.text
    assert r.json()["field"] in ("spec.bodies[0]", "body")


def test_truncated_create_request_names_where(client):
    r = post_json(client, "/v1/worlds", b'{"scene": "bomb_box", "solver": "anal')
    assert r.status_code == 422 and r.json()["field"] == "body" and "line 1 column" in r.json()["detail"]


@pytest.mark.parametrize("raw, field", [
    (b'{"steps": "10"}', "steps"), (b'{"steps": true}', "steps"), (b'{"steps": 2.5}', "steps"),
    (b'{"steps": -1}', "steps"), (b'{"steps": 0}', "steps"), (b'{"steps": 100000000000000000000}', "steps"),
    (b'{"steps": [1]}', "steps"), (b'{"steps": 1, "extra": 1}', "extra"), (b"[]", "body"), (b'"steps"', "body"),
])
def test_wrong_types_and_ranges(client, world, raw, field):
    r = post_json(client, f"/v1/worlds/{world['world_id']}/step", raw)
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field


def test_huge_arrays_within_the_body_limit_are_refused_cheaply(tmp_path):
    with service_client(tmp_path, max_body_bytes=4_000_000, max_bodies=100) as c:
        bodies = b",".join([b'{"size": [1, 1], "mass": 1}'] * 50_000)
        r = post_json(c, "/v1/worlds", b'{"solver": "analytic", "spec": {"bodies": [' + bodies + b"]}}")
        assert r.status_code == 422 and r.json()["field"] == "spec.bodies" and "at most 100" in r.json()["detail"]
        numbers = b",".join([b"0.5"] * 500_000)
        r = post_json(c, "/v1/worlds", b'{"solver": "analytic", "spec": {"bodies": [{"size": [' + numbers + b"]}]}}")
        assert r.status_code == 422 and r.json()["field"] == "spec.bodies[0].size"
        r = post_json(c, "/v1/worlds", b'{"scene": "bomb_box", "solver": "analytic", "params": {'
                      + b",".join(b'"p%d": 1' % i for i in range(10_000)) + b"}}")
        assert r.status_code == 422 and r.json()["field"] == "params"


def test_body_over_the_limit_is_413(client, world):
    raw = b'{"steps": 1, "pad": "' + b"x" * 70_000 + b'"}'
    r = post_json(client, f"/v1/worlds/{world['world_id']}/step", raw)
    assert r.status_code == 413 and r.json()["field"] == "body" and "65536" in r.json()["detail"]
    assert client.get(f"/v1/worlds/{world['world_id']}").json()["step"] == 0


def test_streamed_body_over_the_limit_is_413(client, world):
    def chunks():  # no Content-Length: the limit applies as the bytes arrive
        yield b'{"steps": 1, "pad": "'
        for _ in range(100):
            yield b"x" * 1000
        yield b'"}'

    r = client.post(f"/v1/worlds/{world['world_id']}/step", content=chunks(),
                    headers={"content-type": "application/json"})
    assert r.status_code == 413, r.text
    assert r.json()["field"] == "body"


def test_content_type_other_than_json_is_refused(client, world):
    r = client.post(f"/v1/worlds/{world['world_id']}/step", content=b'{"steps": 3}',
                    headers={"content-type": "text/plain"})
    assert 400 <= r.status_code < 500
    assert client.get(f"/v1/worlds/{world['world_id']}").json()["step"] == 0


def test_errors_never_echo_the_input(client):
    secret = "x" * 5000
    r = client.post("/v1/worlds", json={"scene": "bomb_box", "solver": secret})
    assert r.status_code == 422 and secret not in r.text and len(r.content) < 2000
