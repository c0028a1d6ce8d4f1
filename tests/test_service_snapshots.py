"""Snapshots over HTTP: GET /v1/worlds/{id}/snapshot, then POST /v1/worlds {"snapshot": ...} (with
"copies") continues exactly as the original, on the real learner's hybrid too, and across a
server restart; branches given the same actions stay identical and given different ones
diverge; hostile snapshots are a 422 naming the field and change no world."""
import base64
import copy
import json

import httpx
import msgpack
import numpy as np
import pytest
from fastapi.testclient import TestClient

from client.http import json_document
from engine.catalog import CATALOG, solver_scene
from engine.snapshot import decode, encode
from server_process import running_server
from service.app import create_app
from service.settings import Settings
from service_helpers import service_client

MSGPACK = {"accept": "application/msgpack"}
FOLLOW = 10


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    """The app on the real learner (the shipped models), for hybrid worlds."""
    with TestClient(create_app(Settings(data_dir=tmp_path_factory.mktemp("data"))), base_url="http://127.0.0.1") as c:
        yield c


@pytest.fixture
def client(tmp_path):
    with service_client(tmp_path, max_pairs=500) as c:
        yield c


def created(r):
    assert r.status_code == 201, r.text
    return r.json()


def step(client, world_id, steps=1, actions=None):
    body = {"steps": steps} if actions is None else {"steps": steps, "actions": actions}
    r = client.post(f"/v1/worlds/{world_id}/step", json=body)
    assert r.status_code == 200, r.text
    return r.json()


def side_by_side(client, a, b, steps=FOLLOW, actions=None):
    """Step two worlds one step at a time; every answer's state and hash equal."""
    for k in range(steps):
        one, two = step(client, a, 1, actions if k == 0 else None), step(client, b, 1, actions if k == 0 else None)
        assert one["state"] == two["state"] and one["state_hash"] == two["state_hash"], f"step {one['step']}"
        assert one["step"] == two["step"] and one["stats"] == {**two["stats"], "elapsed_ms": one["stats"]["elapsed_ms"]}


@pytest.mark.parametrize("method", ["box2d-lite", "soft-step"])
@pytest.mark.parametrize("name", list(CATALOG))
def test_a_restored_hybrid_world_continues_bit_for_bit_over_http(real, name, method):
    body = {"scene": name} if method == "box2d-lite" else {"spec": solver_scene(name, method).to_dict()}
    world = created(real.post("/v1/worlds", json={**body, "solver": "hybrid"}))
    step(real, world["world_id"], 40)
    snap = real.get(f"/v1/worlds/{world['world_id']}/snapshot")
    assert snap.status_code == 200 and snap.json()["world"]["solver"] == "hybrid"
    twin = created(real.post("/v1/worlds", json={"snapshot": snap.json()}))
    assert twin["solver"] == "hybrid" and twin["model_version"] == world["model_version"] is not None
    assert twin["scene"] == world["scene"] and twin["step"] == 40
    side_by_side(real, world["world_id"], twin["world_id"])


def test_the_binary_snapshot_is_the_same_document(real):
    world = created(real.post("/v1/worlds", json={"scene": "bomb_pyramid"}))
    step(real, world["world_id"], 50)
    as_json = real.get(f"/v1/worlds/{world['world_id']}/snapshot").json()
    binary = real.get(f"/v1/worlds/{world['world_id']}/snapshot", headers=MSGPACK)
    assert binary.headers["content-type"] == "application/msgpack" and len(binary.content) < len(json.dumps(as_json))
    doc = msgpack.unpackb(binary.content)
    assert doc["checksum"] == as_json["checksum"] and isinstance(doc["arbiters"]["pn"]["data"], bytes)
    assert json_document(doc) == as_json
    twin = created(real.post("/v1/worlds", json={"snapshot": json_document(doc)}))
    side_by_side(real, world["world_id"], twin["world_id"])


def test_a_binary_snapshot_posted_back_as_msgpack_continues_bit_for_bit(real):
    world = created(real.post("/v1/worlds", json={"scene": "bomb_pyramid"}))
    step(real, world["world_id"], 50)
    binary = real.get(f"/v1/worlds/{world['world_id']}/snapshot", headers=MSGPACK).content
    body = msgpack.packb({"snapshot": msgpack.unpackb(binary), "copies": 2}, use_bin_type=True)
    made = real.post("/v1/worlds", content=body, headers={"content-type": "application/msgpack", **MSGPACK})
    assert made.status_code == 201 and made.headers["content-type"] == "application/msgpack"
    a, b = msgpack.unpackb(made.content)["world_ids"]
    side_by_side(real, world["world_id"], a)
    last = step(real, b, FOLLOW)  # the second copy, stepped on its own, reaches the same state
    assert (last["state"], last["state_hash"]) == (lambda w: (w["state"], w["state_hash"]))(
        real.get(f"/v1/worlds/{a}").json())


@pytest.mark.parametrize("body, field", [
    (b"\x81\xa5steps", "body"),  # cut short
    (msgpack.packb({"steps": 1}) + b"\x01", "body"),  # bytes after the body
    (msgpack.packb({"steps": float("nan")}), "steps"),
    (msgpack.packb({"actions": [{"body": 1, "force": [0.0, float("inf")]}]}), "actions[0].force[1]"),
    (msgpack.packb({1: 2}, strict_types=False), "body"),
    (msgpack.packb({"steps": msgpack.ExtType(5, b"x")}), "steps"),
    (b"\x82\xa5steps\x01\xa5steps\x02", "body"),  # a key given twice
])
def test_a_hostile_msgpack_body_is_a_422_naming_where_and_steps_nothing(client, body, field):
    world = created(client.post("/v1/worlds", json={"scene": "bomb_box", "solver": "analytic"}))
    r = client.post(f"/v1/worlds/{world['world_id']}/step", content=body,
                    headers={"content-type": "application/msgpack"})
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field
    assert client.get(f"/v1/worlds/{world['world_id']}").json()["step"] == 0


def test_copies_branch_alike_with_the_same_actions_and_apart_with_different_ones(real):
    world = created(real.post("/v1/worlds", json={"scene": "bomb_stack"}))
    step(real, world["world_id"], 30)
    snap = real.get(f"/v1/worlds/{world['world_id']}/snapshot").json()
    made = real.post("/v1/worlds", json={"snapshot": snap, "copies": 3})
    assert made.status_code == 201 and made.headers["location"] == f"/v1/worlds/{made.json()['world_ids'][0]}"
    a, b, c = made.json()["world_ids"]
    assert made.json()["world"]["state_hash"] == real.get(f"/v1/worlds/{world['world_id']}").json()["state_hash"]
    push = [{"body": 11, "impulse": [0.0, 300.0], "point": [0.3, 14.0]}]
    side_by_side(real, a, b, 20, push)  # the same actions: identical, step by step
    step(real, world["world_id"], 1, push)
    original = step(real, world["world_id"], 19)  # ... and the original, given them too, is the same world
    assert (original["state"], original["state_hash"]) == (lambda w: (w["state"], w["state_hash"]))(
        real.get(f"/v1/worlds/{a}").json())
    other = step(real, c, 25, [{"body": 11, "impulse": [-300.0, 0.0]}])
    assert other["state_hash"] != real.get(f"/v1/worlds/{b}").json()["state_hash"]
    assert other["state"]["position"] != real.get(f"/v1/worlds/{b}").json()["state"]["position"]


def test_copies_of_a_scene_and_the_world_limit(tmp_path):
    with service_client(tmp_path, max_worlds=5) as c:
        made = c.post("/v1/worlds", json={"scene": "bomb_box", "solver": "analytic", "copies": 4}).json()
        assert len(set(made["world_ids"])) == 4 and made["world"]["step"] == 0
        r = c.post("/v1/worlds", json={"scene": "bomb_box", "solver": "analytic", "copies": 2})
        assert r.status_code == 429 and len(c.get("/v1/worlds").json()["worlds"]) == 4  # all or none


def test_an_analytic_snapshot_restores_an_analytic_world(client):
    world = created(client.post("/v1/worlds", json={"scene": "dominos", "solver": "analytic"}))
    step(client, world["world_id"], 45)
    twin = created(client.post("/v1/worlds", json={"snapshot": client.get(
        f"/v1/worlds/{world['world_id']}/snapshot").json()}))
    assert twin["solver"] == "analytic" and twin["model_version"] is None and twin["scene"] == "dominos"
    side_by_side(client, world["world_id"], twin["world_id"])


def test_a_world_that_blew_up_has_no_snapshot(client):
    spec = {"bodies": [{"size": [1, 1], "mass": 1, "velocity": [1.79e308, 0]}], "gravity": [1e308, 0]}
    world = created(client.post("/v1/worlds", json={"spec": spec, "solver": "analytic"}))
    step(client, world["world_id"], 2)
    r = client.get(f"/v1/worlds/{world['world_id']}/snapshot")
    assert r.status_code == 409 and r.json()["error"] == "non_finite_state"


# ------------------------------------------------------------------ hostile snapshots


def sealed(doc, change):
    """The document after `change(snapshot)` on its decoded form, with the checksum written again
    (a checksum proves no accident, so every check behind it must hold on its own)."""
    snap = decode(doc, max_bodies=10 ** 5, max_arbiters=10 ** 6)
    change(snap)
    return encode(snap)


def arrays(**changes):
    def change(snap):
        for name, edit in changes.items():
            snap.arrays[name] = edit(snap.arrays[name].copy())
    return change


def _set(index, value):
    def edit(a):
        a[index] = value
        return a
    return edit


def _bytes_cut(doc):
    doc["arbiters"]["pn"]["data"] = base64.b64encode(base64.b64decode(doc["arbiters"]["pn"]["data"])[:-8]).decode()


def _tampered(doc):
    raw = bytearray(base64.b64decode(doc["bodies"]["data"]))
    raw[3] ^= 1
    doc["bodies"]["data"] = base64.b64encode(bytes(raw)).decode()


HOSTILE = [
    ("not a document", lambda d: [], "snapshot"),
    ("missing part", lambda d: {k: v for k, v in d.items() if k != "joints"}, "snapshot.joints"),
    ("unknown key", lambda d: {**d, "pickle": "gASV"}, "snapshot.pickle"),
    ("foreign version", lambda d: {**d, "format": "hybrid-impulse-snapshot/0"}, "snapshot.format"),
    ("foreign layout", lambda d: {**d, "layout": "0" * 16}, "snapshot.layout"),
    ("tampered", lambda d: _tampered(d) or d, "snapshot.checksum"),
    ("truncated array", lambda d: _bytes_cut(d) or d, "snapshot.arbiters.pn.data"),
    ("not base64", lambda d: {**d, "bodies": {**d["bodies"], "data": "@@@@"}}, "snapshot.bodies.data"),
    ("wrong dtype", lambda d: {**d, "arbiters": {**d["arbiters"], "body1": {**d["arbiters"]["body1"], "dtype": "<f8"}}},
     "snapshot.arbiters.body1.dtype"),
    ("huge shape", lambda d: {**d, "bodies": {**d["bodies"], "shape": [10 ** 9, 6]}}, "snapshot.bodies.shape"),
    ("scene not JSON", lambda d: {**d, "scene": d["scene"][:-3]}, "snapshot.scene"),
    ("scene invalid", lambda d: {**d, "scene": d["scene"].replace('"mass":200.0', '"mass":-1.0')},
     "snapshot.scene.bodies[1].mass"),
    ("scene NaN", lambda d: {**d, "scene": d["scene"].replace('"mass":200.0', '"mass":NaN')}, "snapshot.scene"),
    ("scene too big", lambda d: {**d, "scene": d["scene"].replace('"mass":200.0', '"mass":1' + "0" * 400)},
     "snapshot.scene.bodies[1].mass"),
    ("time", lambda d: sealed(d, lambda s: None) | {"time": 99.0}, "snapshot.time"),
    ("arbiter's body", lambda d: sealed(d, arrays(**{"arbiters.body2": _set(0, 7)})), "snapshot.arbiters.body2[0]"),
    ("static pair", lambda d: sealed(d, arrays(**{"arbiters.body2": _set(0, 0)})), "snapshot.arbiters.body2[0]"),
    ("impulse NaN", lambda d: sealed(d, arrays(**{"arbiters.pn": _set((0, 0), np.nan)})), "snapshot.arbiters.pn[0]"),
    ("count", lambda d: sealed(d, arrays(**{"arbiters.count": _set(0, 3)})), "snapshot.arbiters.count[0]"),
    ("friction", lambda d: sealed(d, arrays(**{"arbiters.friction": _set(0, 0.9)})), "snapshot.arbiters.friction[0]"),
    ("normal", lambda d: sealed(d, arrays(**{"arbiters.normal": _set(0, 0.0)})), "snapshot.arbiters.normal[0]"),
    ("feature", lambda d: sealed(d, arrays(**{"arbiters.feature": _set((0, 1), -5)})), "snapshot.arbiters.feature[0]"),
    ("body NaN", lambda d: sealed(d, arrays(bodies=_set((2, 3), np.inf))), "snapshot.bodies[2]"),
    ("bodies shape", lambda d: sealed(d, arrays(bodies=lambda a: a[:, :5].copy())), "snapshot.bodies"),
    ("solver", lambda d: sealed(d, lambda s: s.info.update(solver="quantum")), "snapshot.world.solver"),
    ("model", lambda d: sealed(d, lambda s: s.info.update(solver="hybrid", model_version="m9")),
     "snapshot.world.model_version"),
    ("label", lambda d: sealed(d, lambda s: s.info.update(scene="pyramid")), "snapshot.world.scene"),
    ("carried", lambda d: sealed(d, lambda s: s.arrays.update({"solver.secret": np.zeros(3)})), "snapshot.solver.secret"),
]


@pytest.mark.parametrize("change, field", [(c, f) for _, c, f in HOSTILE], ids=[name for name, _, _ in HOSTILE])
def test_a_hostile_snapshot_is_a_422_naming_the_field_and_changes_no_world(client, change, field):
    world = created(client.post("/v1/worlds", json={"scene": "bomb_box", "solver": "analytic"}))
    step(client, world["world_id"], 40)  # the bomb on the box: arbiters to tamper with
    doc = client.get(f"/v1/worlds/{world['world_id']}/snapshot").json()
    before = client.get(f"/v1/worlds/{world['world_id']}").json()
    r = client.post("/v1/worlds", json={"snapshot": change(copy.deepcopy(doc)), "copies": 2})
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field, r.json()["detail"]
    assert len(client.get("/v1/worlds").json()["worlds"]) == 1
    assert client.get(f"/v1/worlds/{world['world_id']}").json() == before
    assert client.post("/v1/worlds", json={"snapshot": doc}).status_code == 201  # the untouched one restores


def test_snapshots_keep_to_the_server_limits(tmp_path):
    with service_client(tmp_path / "big") as big:
        world = created(big.post("/v1/worlds", json={"scene": "pyramid_8", "solver": "analytic"}))
        step(big, world["world_id"], 60)
        doc = big.get(f"/v1/worlds/{world['world_id']}/snapshot").json()
    with service_client(tmp_path / "small", max_pairs=20, max_bodies=200) as small:
        r = small.post("/v1/worlds", json={"snapshot": doc})
        assert r.status_code == 422 and r.json()["field"] == "snapshot.arbiters.body1", r.text
    with service_client(tmp_path / "smaller", max_bodies=10) as smaller:
        r = smaller.post("/v1/worlds", json={"snapshot": doc})
        assert r.status_code == 422 and r.json()["field"] == "snapshot.scene.bodies"
    with service_client(tmp_path / "tiny", max_body_bytes=4096) as tiny:
        assert tiny.post("/v1/worlds", json={"snapshot": doc}).status_code == 413


@pytest.mark.parametrize("extra, field", [({"solver": "analytic"}, "solver"), ({"model_k": 8}, "model_k"),
                                          ({"scene": "bomb_box"}, "body")])
def test_a_snapshot_brings_its_own_solver(client, extra, field):
    world = created(client.post("/v1/worlds", json={"scene": "bomb_box", "solver": "analytic"}))
    doc = client.get(f"/v1/worlds/{world['world_id']}/snapshot").json()
    r = client.post("/v1/worlds", json={"snapshot": doc, **extra})
    assert r.status_code == 422 and r.json()["field"] == field


# ------------------------------------------------------------------ across a restart


def test_a_snapshot_continues_bit_for_bit_across_a_server_restart(tmp_path):
    data = tmp_path / "data"
    worlds = {"bomb_stack": {"scene": "bomb_stack"},
              "soft": {"spec": solver_scene("bomb_pyramid", "soft-step", params={"rows": 6}).to_dict()}}
    expected, snapshots = {}, {}
    with running_server(data, tmp_path / "first.log") as (_, url):
        with httpx.Client(base_url=url, timeout=600) as http:  # a first hybrid step may compile kernels
            for key, body in worlds.items():
                world = http.post("/v1/worlds", json={**body, "solver": "hybrid"}).json()
                http.post(f"/v1/worlds/{world['world_id']}/step", json={"steps": 45})
                snapshots[key] = http.get(f"/v1/worlds/{world['world_id']}/snapshot",
                                          headers=MSGPACK).content  # as a client would keep it
                expected[key] = [http.post(f"/v1/worlds/{world['world_id']}/step", json={"steps": 1}).json()
                                 for _ in range(FOLLOW)]
    with running_server(data, tmp_path / "second.log") as (_, url):
        with httpx.Client(base_url=url, timeout=600) as http:
            for key, raw in snapshots.items():
                r = http.post("/v1/worlds", json={"snapshot": json_document(msgpack.unpackb(raw))})
                assert r.status_code == 201, r.text
                assert r.json()["solver"] == "hybrid" and r.json()["model_version"] == expected[key][0]["model_version"]
                for want in expected[key]:
                    got = http.post(f"/v1/worlds/{r.json()['world_id']}/step", json={"steps": 1}).json()
                    assert (got["step"], got["state"], got["state_hash"]) == (want["step"], want["state"],
                                                                              want["state_hash"])
                    assert got["stats"]["learned"] == want["stats"]["learned"]
