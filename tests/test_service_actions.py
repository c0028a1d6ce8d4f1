"""Actions on a step over HTTP: a body driven with impulses, forces and velocity sets equals the
engine API called directly, bit for bit; bad actions are a 422 naming the field and change no
world; msgpack answers carry the same state as JSON ones, packed."""
import msgpack
import numpy as np
import pytest

from engine import World, load_scene
from engine.actions import Actions, drive
from engine.carried import body_rows
from engine.snapshot import state_hash
from service_helpers import post_json, service_client

MSGPACK = {"accept": "application/msgpack"}
# A named bomb over a box on the ground: actions may use index 2 or "bomb".
SPEC = {"name": "driven", "bodies": [
    {"size": [40, 2], "position": [0, -1], "name": "ground"},
    {"size": [1, 1], "mass": 200, "position": [0, 0.5], "name": "box"},
    {"size": [1, 1], "mass": 50, "position": [-3, 4], "velocity": [2, 0], "name": "bomb"}]}
# Requests as a user would send them: a kick at an off-centre point, a held push and spin, a
# velocity set, and the same body by index and by name.
DRIVE = [
    (10, [{"body": "bomb", "impulse": [120.0, 300.0], "point": [-2.6, 4.3]}]),
    (25, [{"body": 2, "force": [400.0, 0.0], "torque": 15.0}]),
    (5, [{"body": "box", "velocity": [0.0, 3.0], "angular_velocity": -1.5}, {"body": 2, "impulse": [-80.0, 0.0]}]),
    (30, None),
    (15, [{"body": "bomb", "impulse": [0.0, 50.0], "point": [0.0, 0.0], "force": [0.0, 900.0]}]),
]


@pytest.fixture
def client(tmp_path):
    with service_client(tmp_path) as c:
        yield c


def create(client, **body):
    r = client.post("/v1/worlds", json={"solver": "analytic", **body})
    assert r.status_code == 201, r.text
    return r.json()


def test_driving_a_body_over_http_equals_the_engine_api(client):
    world = create(client, spec=SPEC)
    url = f"/v1/worlds/{world['world_id']}/step"
    direct = World(load_scene(SPEC))
    for steps, actions in DRIVE:
        body = {"steps": steps} if actions is None else {"steps": steps, "actions": actions}
        r = client.post(url, json=body)
        assert r.status_code == 200, r.text
        drive(direct, Actions.parse(direct, actions), steps)
        got = r.json()
        assert got["state"] == direct.state()  # JSON floats round-trip exactly: bit for bit
        assert got["state_hash"] == state_hash(direct)
    assert direct.step_count == sum(steps for steps, _ in DRIVE)
    # The kicks did move it: the same steps without actions end elsewhere.
    idle = World(load_scene(SPEC))
    idle.step(direct.step_count)
    assert idle.state() != direct.state()


def test_an_off_centre_impulse_spins_a_free_body_as_the_formula_says(client):
    spec = {"bodies": [{"size": [2, 1], "mass": 3, "position": [1, 2]}], "gravity": [0, 0]}
    world = create(client, spec=spec)
    r = client.post(f"/v1/worlds/{world['world_id']}/step",
                    json={"steps": 1, "actions": [{"body": 0, "impulse": [0.0, 6.0], "point": [2.0, 2.0]}]})
    state = r.json()["state"]
    inertia = 3 * (2 ** 2 + 1 ** 2) / 12
    assert state["velocity"][0] == [0.0, 2.0]  # P / m
    assert state["angular_velocity"][0] == pytest.approx(1.0 * 6.0 / inertia)  # r x P / I


def test_a_held_force_lasts_the_request_and_no_longer(client):
    spec = {"bodies": [{"size": [1, 1], "mass": 2}], "gravity": [0, 0]}
    world = create(client, spec=spec)
    url = f"/v1/worlds/{world['world_id']}/step"
    pushed = client.post(url, json={"steps": 30, "actions": [{"body": 0, "force": [4.0, 0.0]}]}).json()
    assert pushed["state"]["velocity"][0][0] == pytest.approx(30 * (1 / 60) * 4.0 / 2)
    coasting = client.post(url, json={"steps": 30}).json()
    assert coasting["state"]["velocity"] == pushed["state"]["velocity"]


@pytest.mark.parametrize("actions, field", [
    ([{"body": 3, "impulse": [1, 0]}], "actions[0].body"),
    ([{"body": 0, "impulse": [1, 0]}], "actions[0].body"),  # the ground: static
    ([{"body": "ground", "force": [1, 0]}], "actions[0].body"),
    ([{"body": "nobody", "force": [1, 0]}], "actions[0].body"),
    ([{"body": True, "force": [1, 0]}], "actions[0].body"),
    ([{"body": 2, "impulse": [1, 0, 0]}], "actions[0].impulse"),
    ([{"body": 2, "impulse": ["1", 0]}], "actions[0].impulse[0]"),
    ([{"body": 2, "point": [1, 0]}], "actions[0].point"),
    ([{"body": 2}], "actions[0]"),
    ([{"body": 2, "colour": "red"}], "actions[0].colour"),
    ([{"body": 2, "torque": 1.0}, {"body": 9, "torque": 1.0}], "actions[1].body"),  # the good first is not applied
    ({"body": 2}, "actions"),
])
def test_bad_actions_are_a_422_naming_the_field_and_change_nothing(client, actions, field):
    world = create(client, spec=SPEC)
    url = f"/v1/worlds/{world['world_id']}"
    before = client.get(url).json()
    r = client.post(f"{url}/step", json={"steps": 5, "actions": actions})
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field
    assert client.get(url).json() == before


@pytest.mark.parametrize("raw, field", [
    (b'{"steps": 1, "actions": [{"body": 2, "impulse": [NaN, 0]}]}', "actions[0].impulse[0]"),
    (b'{"steps": 1, "actions": [{"body": 2, "force": [1e999, 0]}]}', "actions[0].force[0]"),
    (b'{"steps": 1, "actions": [{"body": 2, "torque": -Infinity}]}', "actions[0].torque"),
    (b'{"steps": 1, "actions": [{"body": 2, "velocity": [0, 1' + b"0" * 400 + b']}]}', "actions[0].velocity[1]"),
])
def test_non_finite_actions_are_a_422_naming_the_field(client, raw, field):
    world = create(client, spec=SPEC)
    url = f"/v1/worlds/{world['world_id']}"
    before = client.get(url).json()
    r = post_json(client, f"{url}/step", raw)
    assert r.status_code == 422 and r.json()["field"] == field, r.text
    assert client.get(url).json() == before


def test_an_action_wakes_a_sleeping_island(client):
    spec = {**SPEC, "solver": {"method": "box2d-lite", "sleep": True}}
    spec["bodies"] = SPEC["bodies"][:2]  # the box alone, resting
    world = create(client, spec=spec)
    url = f"/v1/worlds/{world['world_id']}/step"
    client.post(url, json={"steps": 120})
    rested = World(load_scene(spec))
    rested.step(120)
    assert rested.sleep.sleeping_bodies == 1
    kicked = client.post(url, json={"steps": 1, "actions": [{"body": "box", "impulse": [0, 2000]}]}).json()
    assert kicked["state"]["velocity"][1][1] > 0  # it moves: the sleeping island woke


def test_msgpack_answers_pack_the_same_state(client):
    world = create(client, scene="bomb_box")
    url = f"/v1/worlds/{world['world_id']}"
    json_step = client.post(f"{url}/step", json={"steps": 20}).json()
    packed = client.get(url, headers=MSGPACK)
    assert packed.status_code == 200 and packed.headers["content-type"] == "application/msgpack"
    body = msgpack.unpackb(packed.content)
    state = body["state"]
    rows = np.frombuffer(state["data"], dtype=state["dtype"]).reshape(state["shape"])
    assert state["shape"] == [3, 6] and state["dtype"] == "<f8"
    js = json_step["state"]
    assert rows[:, 0:2].tolist() == js["position"] and rows[:, 2].tolist() == js["rotation"]
    assert rows[:, 3:5].tolist() == js["velocity"] and rows[:, 5].tolist() == js["angular_velocity"]
    assert body["state_hash"] == json_step["state_hash"] and body["step"] == 20
    stepped = msgpack.unpackb(client.post(f"{url}/step", json={"steps": 1}, headers=MSGPACK).content)
    direct = World(load_scene("bomb_box"))
    direct.step(21)
    assert stepped["state"]["data"] == body_rows(direct).tobytes() and stepped["stats"]["steps"] == 1
    # JSON stays the default, and a client that prefers JSON gets it.
    for accept in (None, "application/json", "application/json, application/msgpack;q=0.5", "application/msgpack;q=0"):
        r = client.get(url, headers={"accept": accept} if accept else {})
        assert r.headers["content-type"] == "application/json", accept
