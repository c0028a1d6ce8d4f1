"""Shards on Ray behind one ingress, on a cluster of two simulated nodes (ray.cluster_utils.Cluster)
with the buffer and the worlds' snapshots in a throwaway PostgreSQL: the single process's answers
bit for bit, the routes across shards, one /metrics and /readyz, a promoted model on every shard,
kill -9 of a shard under load, a node removed under load, and the command line joining the
cluster. The module starts Ray once (small: a few CPUs, 80 MB object stores, no dashboard)."""
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import httpx
import pytest

ray = pytest.importorskip("ray", reason="the shards run on Ray (the dev extra)")
psycopg = pytest.importorskip("psycopg", reason="the shared buffer needs psycopg (the dev extra)")

import uvicorn  # noqa: E402
from ray import cloudpickle  # noqa: E402
from ray.cluster_utils import Cluster  # noqa: E402

from bench.launcher import LISTENING  # noqa: E402
from client import Client, RequestFailed  # noqa: E402
from engine import World, load_scene  # noqa: E402
from engine.catalog import describe  # noqa: E402
from engine.snapshot import state_hash  # noqa: E402
from learner.buffer_pg import TABLE  # noqa: E402
from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402
from service.shards.serve import build  # noqa: E402
from service_helpers import metric  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NODE = {"num_cpus": 2, "object_store_memory": 80 * 1024 * 1024}
# A dead node is noticed in about a second, not the default fifteen.
FAST_HEALTH = {"health_check_period_ms": 300, "health_check_failure_threshold": 3, "health_check_timeout_ms": 300}
GIB = 1024 ** 3


def quick_retrain(models_dir, buffer_location, max_cases, seed, threads):
    """Retraining's contract in a second (the real one is learner.retrain's, tested on its own): a
    challenger registered and promoted by compare-and-set, in the Ray task's own process."""
    from learner.registry import ModelRegistry

    registry = ModelRegistry(Path(models_dir))
    champion = registry.active_version()
    version = registry.register(registry.load(champion))
    state = "succeeded" if registry.activate(version, expected=champion) else "superseded"
    return {"state": state, "metrics": {"pid": os.getpid()}, "model_version": version}


cloudpickle.register_pickle_by_value(sys.modules[__name__])  # quick_retrain travels to the Ray worker


@pytest.fixture(scope="module")
def cluster():
    cluster = Cluster(initialize_head=True, head_node_args={**NODE, "num_cpus": 3, "include_dashboard": False,
                                                            "_system_config": FAST_HEALTH})
    worker = cluster.add_node(**NODE)
    cluster.wait_for_nodes()
    ray.init(address=cluster.address, namespace="hybrid-impulse-tests", log_to_driver=False)
    cluster.worker = worker
    yield cluster
    ray.shutdown()
    cluster.shutdown()


@pytest.fixture(scope="module")
def database(postgres_server):
    name = f"shards_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(postgres_server, autocommit=True) as admin:
        admin.execute(f"CREATE DATABASE {name}")
    return postgres_server.rsplit("/", 1)[0] + f"/{name}"


@pytest.fixture(scope="module")
def service(cluster, database, tmp_path_factory):
    """The ingress in this process (uvicorn on a thread), two shards on the cluster's nodes."""
    settings = Settings(data_dir=tmp_path_factory.mktemp("data"), port=0, shards=2, buffer_url=database,
                        ray_address=cluster.address, max_worlds=128, cheap_workers=2)
    app, supervisor = build(settings, ray.util.get_node_ip_address(), task=quick_retrain)
    supervisor.start()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)
    port = server.servers[0].sockets[0].getsockname()[1]
    # Long timeouts: a shard whose kernels' cache is stale compiles them at its first step.
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=300) as http:
        http.supervisor, http.settings, http.database = supervisor, settings, database
        for solver in ("analytic", "hybrid", "analytic", "hybrid"):  # one of each on each shard
            world = http.post("/v1/worlds", json={"scene": "bomb_box", "solver": solver}).json()["world_id"]
            http.post(f"/v1/worlds/{world}/step", json={"steps": 2})
            http.delete(f"/v1/worlds/{world}")
        yield http
    server.should_exit = True
    thread.join(20)
    supervisor.stop()


def shards(http):
    return http.get("/v1/shards").json()["shards"]


def create(http, scene="bomb_box", solver="analytic", **more):
    made = http.post("/v1/worlds", json={"scene": scene, "solver": solver, **more})
    assert made.status_code == 201, made.text
    return made.json()


def rss(pid):
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def cases_in(database):
    with psycopg.connect(database) as db:
        return db.execute(f"SELECT COUNT(*) FROM {TABLE}").fetchone()[0]


def test_shards_are_listed_one_a_node_and_new_worlds_spread_evenly(service, cluster):
    listed = shards(service)
    assert [s["shard_id"] for s in listed] == ["s0", "s1"]
    assert len({s["node_id"] for s in listed}) == 2, "SPREAD puts one shard on each node"
    assert all(s["model_version"] == "v0000-box2d-lite-default" and s["pid"] > 0 for s in listed)
    made = [create(service)["world_id"] for _ in range(6)]
    assert sorted(w.split("-")[0] for w in made) == ["s0"] * 3 + ["s1"] * 3
    for world_id in made:
        assert service.delete(f"/v1/worlds/{world_id}").status_code == 204


def test_every_catalog_scene_steps_to_the_single_process_state_hashes(service, tmp_path):
    reference = create_app(Settings(data_dir=tmp_path))  # one process, the real learner and shipped model
    from fastapi.testclient import TestClient

    with TestClient(reference, base_url="http://127.0.0.1") as single:
        for name, _ in describe():
            for solver in ("analytic", "hybrid"):
                ours, theirs = create(service, name, solver), create(single, name, solver)
                assert ours["state_hash"] == theirs["state_hash"], (name, solver)
                for steps in (1, 9, 20):
                    a = service.post(f"/v1/worlds/{ours['world_id']}/step", json={"steps": steps}).json()
                    b = single.post(f"/v1/worlds/{theirs['world_id']}/step", json={"steps": steps}).json()
                    assert (a["step"], a["state_hash"]) == (b["step"], b["state_hash"]), (name, solver, steps)
                service.delete(f"/v1/worlds/{ours['world_id']}")


def test_the_contract_across_shards_listing_batches_snapshots_metrics_and_readiness(service):
    worlds = [create(service)["world_id"] for _ in range(4)]
    assert {w.split("-")[0] for w in worlds} == {"s0", "s1"}
    listed = service.get("/v1/worlds").json()
    assert set(worlds) <= {w["world_id"] for w in listed["worlds"]} and listed["max_worlds"] == 256
    # A batch over both shards, answered in order; an item's error names its place in the request.
    items = [{"world_id": w, "steps": 3} for w in worlds] + [{"world_id": worlds[1], "steps": 1},
                                                             {"world_id": worlds[2], "steps": 99999}]
    results = service.post("/v1/batch/step", json={"items": items}).json()["results"]
    assert [r["status"] for r in results] == [200, 200, 200, 200, 422, 422]
    assert results[4]["error"]["field"] == "items[4].world_id" and "items[1]" in results[4]["error"]["detail"]
    assert results[5]["error"]["field"] == "items[5].steps"
    assert [r["result"]["step"] for r in results[:4]] == [3, 3, 3, 3]
    # A snapshot of a world on one shard, restored as copies on another, continues alike.
    snapshot = service.get(f"/v1/worlds/{worlds[0]}/snapshot").json()
    copies = service.post("/v1/worlds", json={"snapshot": snapshot, "copies": 2}).json()["world_ids"]
    after = [service.post(f"/v1/worlds/{w}/step", json={"steps": 5}).json()["state_hash"] for w in [worlds[0], *copies]]
    assert len(set(after)) == 1
    # Errors are the single process's.
    assert service.post(f"/v1/worlds/{worlds[0]}/step", json={"steps": 3, "expected_step": 0}).json()["error"] == \
        "step_mismatch"
    missing = service.get("/v1/worlds/s1-nothing")
    assert missing.status_code == 404
    assert len(missing.headers.get_list("date")) == len(missing.headers.get_list("server")) == 1  # the ingress's
    assert service.get("/v1/worlds/nothing-at-all").json()["field"] == "world_id"
    assert service.post(f"/v1/worlds/{worlds[0]}/step", content=b'{"steps": NaN}',
                        headers={"content-type": "application/json"}).status_code == 422
    assert service.post(f"/v1/worlds/{worlds[0]}/step", content=b"{}").status_code == 415
    assert service.get("/healthz", headers={"host": "evil.example"}).status_code == 400
    # One /metrics, every series labelled with its shard; one /readyz naming each shard's model.
    text = service.get("/metrics").text
    assert metric(text, "hybrid_impulse_shards", shard="ingress") == 2
    assert metric(text, "hybrid_impulse_steps_total", shard="s0", solver="analytic") > 0
    assert metric(text, "hybrid_impulse_steps_total", shard="s1", solver="analytic") > 0
    ready = service.get("/readyz").json()
    assert ready["ready"] and [s["shard"] for s in ready["shards"]] == ["s0", "s1"]
    for world_id in [*worlds, *copies]:
        assert service.delete(f"/v1/worlds/{world_id}").status_code == 204


def forwarded(http):
    return metric(http.get("/metrics").text, "hybrid_impulse_ingress_forwarded_requests", shard="ingress")


def test_the_client_sends_a_worlds_requests_straight_to_its_shard(service):
    with Client(str(service.base_url)) as api:
        worlds = [api.create(scene="bomb_box", solver="analytic")["world_id"] for _ in range(4)]
        assert {w.split("-")[0] for w in worlds} == {"s0", "s1"}
        before = forwarded(service)
        answers = [api.step(w, 7) for w in worlds] + [api.step(w, 3, expected_step=7) for w in worlds]
        assert api.get(worlds[0])["step"] == 10 and api.snapshot(worlds[1])["step"] == 10
        assert forwarded(service) == before, "a world's request went through the ingress"
        assert {a["state_hash"] for a in answers[4:]} == {analytic_hash_at("bomb_box", 10)}
        with pytest.raises(RequestFailed) as caught:
            api.step(worlds[2], 1, expected_step=3)
        assert caught.value.status == 409 and caught.value.code == "step_mismatch"
        # A shard the client cannot reach: the request goes through the ingress, and the map is learned again.
        prefix = worlds[3].split("-")[0] + "-"
        api._map[prefix] = "http://127.0.0.1:9"
        assert api.step(worlds[3], 1)["step"] == 11 and forwarded(service) == before + 1
        assert api.step(worlds[3], 1)["step"] == 12 and forwarded(service) == before + 1
        for world_id in worlds:
            api.delete(world_id)
    assert [w for w in worlds if service.get(f"/v1/worlds/{w}").status_code != 404] == []


def test_a_promoted_model_reaches_every_shard_and_their_new_hybrid_worlds(service):
    before = service.get("/v1/learner/models").json()["active"]
    job = service.post("/v1/learner/train", json={"seed": 3}).json()
    deadline = time.monotonic() + 60
    while (state := service.get(job["status_url"]).json())["state"] in ("queued", "running"):
        assert time.monotonic() < deadline
        time.sleep(0.1)
    assert state["state"] == "succeeded", state
    version = state["model_version"]
    assert version != before and service.get("/v1/learner/models").json()["active"] == version
    ran_in = state["metrics"]["pid"]
    assert ran_in not in {s["pid"] for s in shards(service)} | {os.getpid()}, "retraining ran off the shards"
    promoted = time.monotonic()
    while {s["model_version"] for s in shards(service)} != {version}:
        assert time.monotonic() - promoted < 5, shards(service)
        time.sleep(0.05)
    for shard in shards(service):
        with httpx.Client(base_url=shard["url"], headers={"host": "127.0.0.1"}, timeout=30) as direct:  # its own
            assert direct.get("/readyz").json()["model_version"] == version
            assert metric(direct.get("/metrics").text, "hybrid_impulse_active_model_info", version=version) == 1
    made = [create(service, "bomb_box", "hybrid") for _ in range(2)]
    assert {w["world_id"].split("-")[0] for w in made} == {"s0", "s1"}
    assert all(w["model_version"] == version for w in made)
    # Rolling back through the ingress is the same push.
    assert service.post(f"/v1/learner/models/{before}/activate", headers={"content-type": "application/json"}) \
        .json()["active"] == before
    assert {s["model_version"] for s in shards(service)} == {before}
    for world in made:
        service.delete(f"/v1/worlds/{world['world_id']}")


class Stepper(threading.Thread):
    """Steps its worlds 2 at a time with `expected_step`, keeping what each answer acknowledged;
    a 409 step_mismatch is a try that went through unanswered, whose step it then adopts."""

    def __init__(self, url, worlds):
        super().__init__(daemon=True)
        self.url, self.acked = url, {w: 0 for w in worlds}
        self.stop, self.mismatches, self.unavailable, self.errors = threading.Event(), 0, 0, []

    def run(self):
        with httpx.Client(base_url=self.url, timeout=30) as http:
            while not self.stop.is_set():
                for world_id, step in list(self.acked.items()):
                    try:
                        r = http.post(f"/v1/worlds/{world_id}/step", json={"steps": 2, "expected_step": step})
                    except httpx.TransportError:
                        self.unavailable += 1
                        continue
                    if r.status_code == 200:
                        self.acked[world_id] = r.json()["step"]
                    elif r.status_code == 409 and r.json()["error"] == "step_mismatch":
                        self.mismatches += 1
                        self.acked[world_id] = r.json()["step"]
                    elif r.status_code == 503:
                        self.unavailable += 1
                        time.sleep(0.02)
                    else:
                        self.errors.append((r.status_code, r.text[:200]))


def analytic_hash_at(scene, step):
    world = World(load_scene(scene))
    world.step(step)
    return state_hash(world)


def back_within(http, worlds, since, limit_s):
    """{world id: its answer} once every world answers again; fails past `limit_s` after `since`."""
    answers = {}
    while len(answers) < len(worlds):
        for world_id in worlds:
            if world_id not in answers:
                r = http.get(f"/v1/worlds/{world_id}")
                if r.status_code == 200:
                    answers[world_id] = r.json()
        assert time.monotonic() - since < limit_s, f"{len(answers)} of {len(worlds)} worlds back in {limit_s} s"
        time.sleep(0.02)
    return answers


def test_kill_minus_nine_of_a_shard_under_load(service):
    analytic = [create(service)["world_id"] for _ in range(6)]
    hybrid = [create(service, "bomb_stack", "hybrid")["world_id"] for _ in range(4)]
    steppers = [Stepper(str(service.base_url), analytic), Stepper(str(service.base_url), hybrid)]
    for s in steppers:
        s.start()
    time.sleep(2.0)
    victim = shards(service)[0]
    on_victim = [w for w in analytic + hybrid if w.startswith(victim["shard_id"] + "-")]
    assert on_victim
    cases = cases_in(service.database)
    assert cases > 0, "the hybrid worlds deferred nothing: no buffer case to count"
    acked = {w: s.acked[w] for s in steppers for w in s.acked}
    os.kill(victim["pid"], signal.SIGKILL)
    killed = time.monotonic()
    back = back_within(service, on_victim, killed, 5.0)
    for world_id in on_victim:
        assert back[world_id]["step"] >= acked[world_id], "a world came back before an acknowledged step"
    time.sleep(1.0)
    for s in steppers:
        s.stop.set()
        s.join(30)
    assert not [e for s in steppers for e in s.errors], [e for s in steppers for e in s.errors]
    assert cases_in(service.database) >= cases, "an acknowledged buffer case was lost"
    # Every analytic world is where its acknowledged steps put it, no step made twice: its state is
    # the engine's after exactly that many steps.
    final = {w: service.get(f"/v1/worlds/{w}").json() for w in analytic}
    for world_id, world in final.items():
        assert world["step"] == steppers[0].acked[world_id]
        assert world["state_hash"] == analytic_hash_at("bomb_box", world["step"])
    listing = service.get("/v1/shards").json()
    assert listing["failovers"] >= 1 and victim["shard_id"] not in {s["shard_id"] for s in listing["shards"]}
    deadline = time.monotonic() + 60
    while len(shards(service)) < 2:  # a new shard takes the lost one's place
        assert time.monotonic() < deadline
        time.sleep(0.2)
    for world_id in analytic + hybrid:
        service.delete(f"/v1/worlds/{world_id}")


def test_a_node_removed_under_load_has_its_worlds_rehomed(service, cluster):
    worker_node = cluster.worker.node_id
    before = shards(service)
    assert worker_node in {s["node_id"] for s in before}
    worlds = [create(service)["world_id"] for _ in range(8)]
    doomed = {s["shard_id"] for s in before if s["node_id"] == worker_node}
    on_node = [w for w in worlds if w.split("-")[0] in doomed]
    assert on_node and len(on_node) < len(worlds)
    stepper = Stepper(str(service.base_url), worlds)
    stepper.start()
    time.sleep(1.0)
    cluster.remove_node(cluster.worker, allow_graceful=False)
    removed = time.monotonic()
    # The node's processes may answer for a moment after its raylet is gone: done once no listed
    # shard is on it (the supervisor saw them die and moved their worlds) and its worlds answer.
    while any(s["node_id"] == worker_node for s in shards(service)):
        assert time.monotonic() - removed < 30.0, shards(service)
        time.sleep(0.05)
    back = back_within(service, on_node, removed, 30.0)
    stepper.stop.set()
    stepper.join(30)
    assert not stepper.errors, stepper.errors
    assert all(s["node_id"] != worker_node for s in shards(service))
    for world_id in worlds:
        world = service.get(f"/v1/worlds/{world_id}").json()
        assert world["step"] == stepper.acked[world_id] >= back.get(world_id, world)["step"]
        assert world["state_hash"] == analytic_hash_at("bomb_box", world["step"])
    for world_id in worlds:
        service.delete(f"/v1/worlds/{world_id}")


def test_each_shard_stays_under_one_gib(service):
    for shard in shards(service):
        if shard["node_ip"] and Path(f"/proc/{shard['pid']}").exists():
            assert rss(shard["pid"]) < GIB, shard


def test_serve_joins_the_cluster_from_the_command_line(cluster, tmp_path):
    log_path = tmp_path / "serve.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "cli.main", "serve", "--ray-address", cluster.address,
                                 "--shards", "1", "--port", "0", "--data-dir", str(tmp_path / "data")],
                                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    try:
        url, deadline = None, time.monotonic() + 90
        while url is None:
            assert proc.poll() is None and time.monotonic() < deadline, log_path.read_text()[-3000:]
            found = LISTENING.search(log_path.read_text())
            url = found.group(1) if found else None
            time.sleep(0.1)
        with httpx.Client(base_url=url, timeout=30) as http:
            [shard] = shards(http)
            world = create(http)
            assert world["world_id"].startswith(shard["shard_id"] + "-")
            assert http.post(f"/v1/worlds/{world['world_id']}/step", json={"steps": 10}).json()["state_hash"] == \
                analytic_hash_at("bomb_box", 10)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) in (0, -signal.SIGTERM)
    assert "Traceback" not in log_path.read_text()
