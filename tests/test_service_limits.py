"""The smaller findings, through the app: huge integers, work budgets, TTL after a long step,
/metrics off the event loop, the list beside a step in progress, bounded jobs, superseded retrains."""
import threading
import time
from contextlib import contextmanager

import pytest

from engine import World, load_scene
from engine.solvers.box2d_lite import Box2DLiteSolver
from learner_doubles import ControlledTraining, MemoryBuffer, MemoryRegistry, double_learner, make_solver
from service.learning import Learner
from service.stepping import INLINE_WORK
from service.training import TrainingJobs
from service_helpers import JSON, post_json, service_client

HUGE = "1" + "0" * 400


@pytest.mark.parametrize("raw, field", [
    ('{"scene": "bomb_box", "params": {"x": %s}}' % HUGE, "params.x"),
    ('{"scene": "bomb_box", "params": {"x": -%s}}' % HUGE, "params.x"),
    ('{"spec": {"format": "impulse-scene/1", "bodies": [{"size": [%s, 1]}]}}' % HUGE, "spec.bodies[0].size[0]"),
])
def test_a_400_digit_integer_is_a_422_naming_the_field(tmp_path, raw, field):
    with service_client(tmp_path) as client:
        r = post_json(client, "/v1/worlds", raw.encode())
        assert r.status_code == 422, r.text
        assert r.json()["field"] == field
        world = client.post("/v1/worlds", json={"scene": "single_box", "solver": "analytic"}).json()
        r = post_json(client, f"/v1/worlds/{world['world_id']}/step", ('{"steps": %s}' % HUGE).encode())
        assert r.status_code == 422 and r.json()["field"] == "steps"


def test_a_request_stops_at_its_work_budget_with_the_state_it_reached(tmp_path):
    with service_client(tmp_path, max_request_work=200_000) as client:
        world = client.post("/v1/worlds", json={"scene": "pyramid_11", "solver": "analytic"}).json()
        url = f"/v1/worlds/{world['world_id']}"
        body = client.post(f"{url}/step", json={"steps": 5000}).json()
        assert body["truncated"] is True and body["truncated_reason"] == "request_work"
        assert 0 < body["stats"]["steps"] < 5000 and body["step"] == body["stats"]["steps"]
        assert body["stats"]["work"] >= 200_000
        assert client.get(url).json()["state"] == body["state"]
        small = client.post(f"{url}/step", json={"steps": 2}).json()
        assert small["truncated"] is False and small["truncated_reason"] is None and small["stats"]["steps"] == 2


def test_a_world_that_grows_over_its_budget_stops_and_is_refused_until_reset(tmp_path):
    # pyramid_11 starts with no touching pairs and settles into dozens.
    with service_client(tmp_path, max_pairs=20) as client:
        world = client.post("/v1/worlds", json={"scene": "pyramid_11", "solver": "analytic"})
        assert world.status_code == 201, world.text
        url = world.headers["location"]
        body = client.post(f"{url}/step", json={"steps": 200}).json()
        assert body["truncated"] is True and body["truncated_reason"] == "world_budget"
        refused = client.post(f"{url}/step", json={"steps": 1})
        assert refused.status_code == 409 and refused.json()["error"] == "over_budget"
        assert client.post(f"{url}/reset", headers=JSON).json()["step"] == 0
        assert client.post(f"{url}/step", json={"steps": 1}).status_code == 200


def test_a_step_longer_than_the_ttl_leaves_the_world_alive(tmp_path):
    # One request sized to outlast the TTL three times over on this machine (timed on a world
    # outside the service first), so the only gaps are the one before it and the one after,
    # each far shorter than the TTL even while other threads of the suite hold the interpreter.
    ttl = 1.0
    probe = World(load_scene("pyramid_20"))
    probe.step(50)
    started = time.perf_counter()
    probe.step(200)
    steps = int(3 * ttl / ((time.perf_counter() - started) / 200)) + 1
    with service_client(tmp_path, world_ttl_s=ttl, max_steps=steps, max_request_work=10 ** 12) as client:
        world = client.post("/v1/worlds", json={"scene": "pyramid_20", "solver": "analytic"}).json()
        url = f"/v1/worlds/{world['world_id']}"
        body = client.post(f"{url}/step", json={"steps": steps}).json()
        assert body["stats"]["elapsed_ms"] > ttl * 1e3 and not body["truncated"]
        assert client.get(url).json()["step"] == steps  # idle only from the end of the request
        time.sleep(2 * ttl + 0.1)
        assert client.get(url).status_code == 404  # idle for longer than the TTL: gone


class SlowCountBuffer(MemoryBuffer):
    """A buffer whose count waits, as a real one waits for a commit in progress."""

    def __init__(self):
        super().__init__()
        self.release = threading.Event()
        self.counting = threading.Event()

    def size(self):
        self.counting.set()
        self.release.wait(10)
        return super().size()


def test_metrics_counts_the_buffer_off_the_event_loop(tmp_path):
    registry = MemoryRegistry()
    buffer = SlowCountBuffer()
    learner = Learner(registry, buffer, make_solver, ControlledTraining(registry))
    with service_client(tmp_path, learner) as client:
        got = {}
        scrape = threading.Thread(target=lambda: got.update(r=client.get("/metrics")))
        scrape.start()
        assert buffer.counting.wait(10)
        start = time.perf_counter()
        assert client.get("/healthz").status_code == 200
        assert client.get("/v1/worlds").status_code == 200
        waited = time.perf_counter() - start
        buffer.release.set()
        scrape.join(10)
    assert waited < 1.0 and got["r"].status_code == 200


class BlockingSolver:
    """The analytic solve (a plain ContactSolver, so the step calls its solve), holding its step
    at `gate` when asked to."""

    kind = name = "hybrid"

    def __init__(self):
        self.inner = Box2DLiteSolver()
        self.gate = threading.Event()
        self.gate.set()
        self.inside = threading.Event()
        self.model_version = "m1"
        self.threads = []  # the thread of each solve

    def solve(self, world):
        self.threads.append(threading.get_ident())
        self.inside.set()
        self.gate.wait(10)
        return self.inner.solve(world)


@contextmanager
def blocking_worlds(tmp_path):
    """A service whose hybrid worlds step through BlockingSolvers: (client, the solvers made)."""
    registry = MemoryRegistry()
    solvers = []

    def blocking_solver(kind, scene, **_):
        solvers.append(BlockingSolver())
        return solvers[-1]

    learner = Learner(registry, MemoryBuffer(), blocking_solver, ControlledTraining(registry))
    with service_client(tmp_path, learner) as client:
        yield client, solvers


def test_the_list_answers_from_published_summaries_during_a_step(tmp_path, monkeypatch):
    with blocking_worlds(tmp_path) as (client, solvers):
        world = client.post("/v1/worlds", json={"scene": "bomb_box_0", "solver": "hybrid"}).json()
        url = f"/v1/worlds/{world['world_id']}"
        assert client.post(f"{url}/step", json={"steps": 3}).json()["step"] == 3
        solver = solvers[0]
        solver.gate.clear()
        solver.inside.clear()
        # Over INLINE_WORK, so on a stepping thread (a small run steps on the event loop, and nothing reads meanwhile).
        stepping = threading.Thread(target=lambda: client.post(f"{url}/step", json={"steps": INLINE_WORK}))
        stepping.start()
        assert solver.inside.wait(10)  # the world is in the middle of a step
        with monkeypatch.context() as patch:  # reading the world now would be reading half a step
            patch.setattr(World, "contact_count", property(lambda w: (_ for _ in ()).throw(
                AssertionError("the list read a world in mid-step"))))
            patch.setattr(World, "is_finite", lambda w: (_ for _ in ()).throw(
                AssertionError("the list read a world in mid-step")))
            response = client.get("/v1/worlds")
        solver.gate.set()
        assert response.status_code == 200, response.text
        listed = response.json()["worlds"]
        stepping.join(10)
        assert [w["step"] for w in listed] == [3]  # the last published summary, read without the world
        assert client.get("/v1/worlds").json()["worlds"][0]["step"] == 3 + INLINE_WORK


def test_a_small_run_steps_on_the_event_loop_and_a_large_one_on_a_stepping_thread(tmp_path):
    with blocking_worlds(tmp_path) as (client, solvers):
        world = client.post("/v1/worlds", json={"scene": "bomb_box_0", "solver": "hybrid"}).json()
        url = f"/v1/worlds/{world['world_id']}/step"
        loop_thread = client.portal.call(threading.get_ident)  # the app's event loop runs on the portal's thread
        assert client.post(url, json={"steps": 3}).json()["step"] == 3
        assert set(solvers[0].threads) == {loop_thread}
        assert client.post(url, json={"steps": INLINE_WORK}).json()["step"] == 3 + INLINE_WORK
        assert solvers[0].threads[-1] != loop_thread  # handed to a stepping thread
        assert client.get("/healthz").status_code == 200


def test_the_job_list_keeps_only_the_newest_finished_jobs():
    jobs = TrainingJobs(lambda seed, progress: {"state": "rejected", "metrics": {}}, max_jobs=3)
    try:
        for seed in range(8):
            job = jobs.submit(seed)
            for _ in range(200):
                if jobs.get(job.job_id).state == "rejected":
                    break
                time.sleep(0.01)
        kept = jobs.jobs()
        assert len(kept) == 3 and [j.seed for j in kept] == [5, 6, 7]
    finally:
        jobs.shutdown()


class OperatorRollsBack(ControlledTraining):
    """A retrain during which an operator activates another model: it finishes `superseded`."""

    def __call__(self, seed, progress=None):
        progress(0.5, "halfway")
        self.started.set()
        self._release.wait(10)
        self.registry.register("m2")  # registered, not activated: the operator's choice stands
        return {"state": "superseded", "metrics": {}, "model_version": "m2"}


def test_an_activation_during_a_retrain_survives_it(tmp_path):
    registry = MemoryRegistry(versions=("m0", "m1"), active="m1")
    training = OperatorRollsBack(registry)
    with service_client(tmp_path, double_learner(registry, training)) as client:
        url = client.post("/v1/learner/train", headers=JSON).json()["status_url"]
        assert training.started.wait(10)
        assert client.post("/v1/learner/models/m0/activate", headers=JSON).json() == {"active": "m0"}
        training.release()
        for _ in range(200):
            job = client.get(url).json()
            if job["state"] not in ("queued", "running"):
                break
            time.sleep(0.02)
        assert job["state"] == "superseded" and job["model_version"] == "m2"
        assert client.get("/v1/learner/models").json()["active"] == "m0"
