"""A shard keeps each world's latest snapshot at the end of every request that changed it, and
another shard makes the worlds again from them, under their own ids, bit for bit (files or
PostgreSQL); a write cut off half way leaves the one before it; the single process keeps nothing."""
import pytest
from fastapi.testclient import TestClient

from learner_doubles import double_learner
from service.app import create_app
from service.settings import Settings
from service.snapshot_files import HEADER, FileSnapshots
from service.world_keeper import WorldKeeper

JSON = {"content-type": "application/json"}


def shard_client(tmp_path, shard_id, store):
    app = create_app(Settings(data_dir=tmp_path / shard_id), open_learner=lambda _s: double_learner(),
                     shard_id=shard_id, keeper=WorldKeeper(store))
    return TestClient(app, base_url="http://127.0.0.1")


def stores(tmp_path, request):
    if request.param == "files":
        return FileSnapshots(tmp_path / "snapshots")
    pytest.importorskip("psycopg", reason="the PostgreSQL store needs psycopg (the dev extra)")
    from service.snapshot_pg import PostgresSnapshots

    return PostgresSnapshots(request.getfixturevalue("postgres_url"))


@pytest.fixture(params=["files", "postgresql"])
def store(tmp_path, request):
    kept = stores(tmp_path, request)
    yield kept
    kept.close()


def test_every_changing_request_is_kept_and_another_shard_restores_it_exactly(tmp_path, store):
    with shard_client(tmp_path, "s0", store) as s0:
        made = s0.post("/v1/worlds", json={"scene": "bomb_box", "solver": "analytic", "copies": 3}).json()
        ids = made["world_ids"]
        assert all(w.startswith("s0-") for w in ids)
        s0.post(f"/v1/worlds/{ids[0]}/step", json={"steps": 40})
        s0.post("/v1/batch/step", json={"items": [{"world_id": ids[1], "steps": 7}]})
        s0.post(f"/v1/worlds/{ids[2]}/step", json={"steps": 9})
        s0.post(f"/v1/worlds/{ids[2]}/reset", headers=JSON)
        kept = {w: s0.get(f"/v1/worlds/{w}").json() for w in ids}
        other = s0.post("/v1/worlds", json={"scene": "pendulum", "solver": "analytic"}).json()["world_id"]
        assert s0.delete(f"/v1/worlds/{other}").status_code == 204
        assert other not in store.candidates("s0-")
        with shard_client(tmp_path, "s1", store) as s1:
            svc = s1.app.state.service
            restored = svc.keeper.restore("s0-", svc.settings, svc.learner)
            assert sorted(r[0] for r in restored) == sorted(ids)
            for world_id, world, label, kind, version, passes in restored:
                svc.worlds.adopt(world_id, world, label, kind, version, passes)
            for w in ids:
                again = s1.get(f"/v1/worlds/{w}").json()
                assert (again["step"], again["state_hash"], again["state"]) == \
                    (kept[w]["step"], kept[w]["state_hash"], kept[w]["state"])
            # They continue as the originals would have.
            assert s1.post(f"/v1/worlds/{ids[0]}/step", json={"steps": 5}).json()["state_hash"] == \
                s0.post(f"/v1/worlds/{ids[0]}/step", json={"steps": 5}).json()["state_hash"]


def test_a_write_cut_off_half_way_leaves_the_state_before(tmp_path):
    store = FileSnapshots(tmp_path / "snapshots")
    with shard_client(tmp_path, "s0", store) as s0:
        world = s0.post("/v1/worlds", json={"scene": "bomb_stack", "solver": "analytic"}).json()["world_id"]
        before = s0.post(f"/v1/worlds/{world}/step", json={"steps": 10}).json()
        s0.post(f"/v1/worlds/{world}/step", json={"steps": 10})
        svc = s0.app.state.service
        newest = max((0, 1), key=lambda half: HEADER.unpack_from(store._path(world, half).read_bytes())[1])
        data = bytearray(store._path(world, newest).read_bytes())
        data[HEADER.size + len(data) // 2] ^= 0xFF  # a torn write: the header whole, the payload not
        store._path(world, newest).write_bytes(bytes(data))
        restored = FileSnapshots(tmp_path / "snapshots")
        [(world_id, back, *_)] = WorldKeeper(restored).restore("s0-", svc.settings, svc.learner)
        assert world_id == world and back.step_count == before["step"] == 10
        # The next write goes over the torn file, never over the good one.
        assert restored._next[world][0] == newest


def test_the_single_process_keeps_nothing(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path), open_learner=lambda _s: double_learner()),
                    base_url="http://127.0.0.1") as client:
        world = client.post("/v1/worlds", json={"scene": "bomb_box", "solver": "analytic"}).json()["world_id"]
        assert "-" not in world and len(world) == 32
        assert client.post(f"/v1/worlds/{world}/step", json={"steps": 3}).status_code == 200
        assert "shard" not in client.get("/readyz").json()
    assert not (tmp_path / "snapshots").exists()


def test_a_state_no_longer_finite_is_not_kept_over_the_last_finite_one(tmp_path):
    store = FileSnapshots(tmp_path / "snapshots")
    with shard_client(tmp_path, "s0", store) as s0:
        world = s0.post("/v1/worlds", json={"scene": "bomb_box", "solver": "analytic"}).json()["world_id"]
        s0.post(f"/v1/worlds/{world}/step", json={"steps": 4})
        svc = s0.app.state.service
        entry = svc.worlds.get(world)
        entry.world.step(2)
        entry.world.body_block[0] = float("nan")  # a step that blew up, say
        assert not entry.world.is_finite()
        svc.keeper.keep(entry)
        svc.keeper.keep(entry)  # twice: kept, it would be over both files
        [(_, back, *_)] = WorldKeeper(FileSnapshots(tmp_path / "snapshots")).restore("s0-", svc.settings,
                                                                                    svc.learner)
        assert back.step_count == 4
