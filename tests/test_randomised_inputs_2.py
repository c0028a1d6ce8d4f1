"""Findings of the second seeded robustness audit (docs/notes/2026-12-17-session-13-robustness.md):
each test is an input, a data directory or an interleaving that once gave a 500, a service that
would not start, or lost or corrupted something, checked against the real app, the real
learner or the real server process."""
import math
import os
import sqlite3
import subprocess
import sys
import textwrap

import pytest
from fastapi.testclient import TestClient

from conftest import ROOT
from engine.scene import MIN_DT
from learner.atomic import publish_dir, staging_dir
from learner.defaults import default_model_dir, shipped_methods
from learner.model import load_model
from learner.registry import ModelRegistry
from service.app import create_app
from service.learning import open_learner
from service.settings import Settings
from service_helpers import JSON, metric, post_json, service_client

# Far longer than any child process here takes, so only one that hangs runs into it.
HANG_LIMIT_S = 240


def run_child(code):
    """Run `code` in a fresh interpreter at the repository root."""
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, capture_output=True, text=True,
                          timeout=HANG_LIMIT_S)
    assert done.returncode == 0, done.stderr[-2000:]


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



@pytest.mark.parametrize("raw, field", [
    (b'{"spec": {"name": "a\\ud800b", "bodies": [{"size": [1, 1], "mass": null}]}, "solver": "analytic"}',
     "spec.name"),
    (b'{"scene": "single_box", "solver": "analytic", "params": {"\\udc80": 1}}', "params"),  # a key: not echoed
    # The same half encoded as UTF-8 bytes: not UTF-8 text (json.loads took it from bytes).
    (b'{"spec": {"name": "a\xed\xa0\x80", "bodies": [{"size": [1, 1], "mass": null}]}, "solver": "analytic"}',
     "body"),
])
def test_half_a_surrogate_pair_is_a_422_and_leaves_the_world_list_readable(tmp_path, raw, field):
    # json decodes "\ud800" to a string UTF-8 cannot encode: the world was created, its answer
    # failed to serialise (a 500), and from then on GET /v1/worlds was a 500 for every client.
    with service_client(tmp_path) as client:
        r = post_json(client, "/v1/worlds", raw)
        assert r.status_code == 422 and r.json()["field"] == field, r.text
        assert client.get("/v1/worlds").json()["worlds"] == []
        # A whole pair is one character, and an escaped backslash before "u" is no escape at all.
        ok = '{"spec": {"name": "\\ud83d\\ude00 \\\\ud800", "bodies": [{"size": [1, 1], "mass": null}]}, ' \
             '"solver": "analytic"}'
        r = post_json(client, "/v1/worlds", ok.encode())
        assert r.status_code == 201 and r.json()["scene"] == "inline:\U0001F600 \\ud800", r.text
        assert client.get("/v1/worlds").status_code == 200


# ---------------------------------------------------------------- a damaged data directory


def real_service(data_dir):
    """A TestClient on the app with the real learner (registry and buffer) on `data_dir`."""
    return TestClient(create_app(Settings(data_dir=data_dir)), base_url="http://127.0.0.1",
                      raise_server_exceptions=False)


def real_learner(data_dir):
    """The real learner (registry and buffer) on `data_dir`, as the service opens it."""
    return open_learner(Settings(data_dir=data_dir))


def version_dir(data_dir, version="v0000-box2d-lite-default"):
    return data_dir / "models" / "models" / version


# A second sound version beside the shipped one, registered by first_start.
SPARE = "v0001-box2d-lite-spare"


def first_start(data_dir):
    with real_service(data_dir) as client:
        assert client.get("/readyz").status_code == 200
    ModelRegistry(data_dir / "models").register(load_model(default_model_dir("box2d-lite")), SPARE)


DAMAGE = {
    "model.json truncated": lambda d: (d / "model.json").write_text((d / "model.json").read_text()[:100]),
    "model.json not an object": lambda d: (d / "model.json").write_text("[1, 2]"),
    "model.json without its keys": lambda d: (d / "model.json").write_text('{"format": "hybrid-impulse-model/1"}'),
    "weights not a zip": lambda d: (d / "weights.npz").write_bytes(b"\x93NUMPY garbage"),
    "weights truncated": lambda d: (d / "weights.npz").write_bytes((d / "weights.npz").read_bytes()[:300]),
    "weights missing": lambda d: (d / "weights.npz").unlink(),
}


@pytest.mark.parametrize("damage", DAMAGE)
def test_an_unloadable_active_model_leaves_a_service_that_serves_and_says_why(tmp_path, damage):
    # The app's start-up loaded the active model and let any error out: the service did not start.
    first_start(tmp_path)
    DAMAGE[damage](version_dir(tmp_path))
    with real_service(tmp_path) as client:
        ready = client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["model_version"] is None
        assert "v0000-box2d-lite-default cannot be loaded" in ready.json()["reasons"][0]
        for solver, status in (("analytic", 201), ("hybrid", 201), ("learned", 409)):
            r = client.post("/v1/worlds", json={"scene": "pyramid_4", "solver": solver})
            assert r.status_code == status, r.text
            if status == 201:
                stepped = client.post(f"{r.headers['location']}/step", json={"steps": 30})
                assert stepped.status_code == 200 and stepped.json()["stats"]["learned"] == 0
        assert client.get("/v1/learner/models").status_code == 200
        # Activating it again is refused, and a sound version can be activated instead.
        r = client.post("/v1/learner/models/v0000-box2d-lite-default/activate", headers=JSON)
        assert r.status_code == 409 and r.json()["error"] == "unusable_model"
        assert client.post(f"/v1/learner/models/{SPARE}/activate", headers=JSON).status_code == 200
        assert client.get("/readyz").status_code == 200


def test_a_damaged_version_is_listed_but_never_chosen_or_activated(tmp_path):
    # Listing the models read every model.json and let a bad one out (a 500 on the list, on every
    # world of another method and on every activation); an activation wrote ACTIVE before loading.
    first_start(tmp_path)
    DAMAGE["model.json truncated"](version_dir(tmp_path, SPARE))
    with real_service(tmp_path) as client:
        models = client.get("/v1/learner/models")
        assert models.status_code == 200, models.text
        listed = {v["version"]: v for v in models.json()["versions"]}
        assert listed[SPARE]["method"] is None and listed[SPARE]["error"]
        soft = {"bodies": [{"size": [4, 1], "mass": None}, {"size": [1, 1], "mass": 1, "position": [0, 0.99]}],
                "solver": {"method": "soft-step"}}
        r = client.post("/v1/worlds", json={"spec": soft, "solver": "hybrid"})
        assert r.status_code == 201, r.text
        stepped = client.post(f"{r.headers['location']}/step", json={"steps": 10}).json()
        assert stepped["stats"]["learned"] == 0
        assert stepped["stats"]["deferral_reasons"]["method_mismatch"] == stepped["stats"]["deferred"] > 0
        r = client.post(f"/v1/learner/models/{SPARE}/activate", headers=JSON)
        assert r.status_code == 409 and r.json()["field"] == "version"
        assert client.get("/readyz").json()["model_version"] == "v0000-box2d-lite-default"
    assert (tmp_path / "models" / "ACTIVE").read_text().strip() == "v0000-box2d-lite-default"


def test_a_buffer_that_cannot_be_read_is_a_503_and_the_scrape_still_answers(tmp_path):
    # The buffer wrapped its write errors but not its reads: a database damaged (or its table
    # gone) after start-up made GET /v1/learner/buffer and every /metrics scrape a 500.
    with real_service(tmp_path) as client:
        world = client.post("/v1/worlds", json={"scene": "pyramid_5", "solver": "hybrid"}).headers["location"]
        assert client.post(f"{world}/step", json={"steps": 60}).status_code == 200
        assert client.get("/v1/learner/buffer").json()["size"] > 0
        with sqlite3.connect(tmp_path / "buffer.sqlite3") as db:
            db.execute("DROP TABLE cases")
        r = client.get("/v1/learner/buffer")
        assert r.status_code == 503 and r.json()["error"] == "buffer_unavailable"
        scrape = client.get("/metrics")
        assert scrape.status_code == 200 and math.isnan(metric(scrape.text, "hybrid_impulse_buffer_cases"))
        assert client.get(world).status_code == 200


# ---------------------------------------------------------------- two processes on one data directory


def test_a_start_up_leaves_another_processs_model_write_alone(tmp_path):
    # A service starting on a data directory removed every staging directory there, including
    # the one a running retrain (another process) was writing: its publish then failed.
    registry = ModelRegistry(tmp_path)
    model = load_model(default_model_dir("box2d-lite"))
    with staging_dir(registry.models) as tmp:  # the other process, between writing and renaming
        model.write_files(tmp)
        ModelRegistry(tmp_path).clean_staging()  # a second service starting meanwhile
        publish_dir(tmp, registry.path("v0001-box2d-lite"))
    assert registry.load("v0001-box2d-lite").method == "box2d-lite"
    # What a dead writer left is still removed.
    run_child(f"""
        import os
        from learner.atomic import staging_dir
        with staging_dir({str(registry.models)!r}) as tmp:
            (tmp / "model.json").write_text("{{")
            os._exit(0)
    """)
    assert [p.name for p in registry.models.iterdir() if p.name.startswith(".tmp-")]
    registry.clean_staging()
    assert not [p.name for p in registry.models.iterdir() if p.name.startswith(".tmp-")]


TWO_WRITERS = """
    import sys
    from multiprocessing import Barrier, get_context
    from pathlib import Path

    def write(root, barrier, n):
        from learner.defaults import default_model_dir
        from learner.model import load_model
        from learner.registry import ModelRegistry
        registry = ModelRegistry(Path(root))
        model = load_model(default_model_dir("box2d-lite"))
        barrier.wait()
        registry.ensure_default()  # two services starting at once
        for _ in range(n):
            registry.register(model)  # two retrains finishing at once

    if __name__ == "__main__":
        context = get_context("spawn")
        barrier = context.Barrier(2)
        procs = [context.Process(target=write, args=(sys.argv[1], barrier, 12)) for _ in range(2)]
        for p in procs:
            p.start()
        for p in procs:
            p.join()
        print(*(p.exitcode for p in procs))
"""


def test_two_processes_registering_at_once_get_a_version_each(tmp_path):
    # Each process chose the next version name under its own thread lock only: two processes
    # picked the same name and one failed with FileExistsError after its whole retrain; two
    # starting at once both installed the shipped default and one failed to open its learner.
    script = tmp_path / "two_writers.py"
    script.write_text(textwrap.dedent(TWO_WRITERS))
    done = subprocess.run([sys.executable, str(script), str(tmp_path / "data")], cwd=ROOT, capture_output=True,
                          text=True, timeout=HANG_LIMIT_S, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert done.stdout.split() == ["0", "0"], done.stderr[-3000:]
    registry = ModelRegistry(tmp_path / "data")
    names = [v["version"] for v in registry.versions()]
    assert len(names) == len(set(names)) == 24 + len(shipped_methods())
    assert registry.active_version() == "v0000-box2d-lite-default"


# ---------------------------------------------------------------- odd but valid scenes


def resting_box(dt, method):
    return {"bodies": [{"size": [40, 1], "mass": None}, {"size": [1, 1], "mass": 1, "position": [0, 0.99]}],
            "dt": dt, "solver": {"method": method}}


@pytest.mark.parametrize("dt", [5e-324, 1e-300])
@pytest.mark.parametrize("solver", ["analytic", "hybrid"])
@pytest.mark.parametrize("method", ["box2d-lite", "soft-step"])
def test_a_time_step_too_short_to_invert_is_a_422(tmp_path, dt, solver, method):
    # A positive dt passed validation however small: the hybrid's case budget (steps per second,
    # 1 / dt) overflowed at world creation, and soft-step's substep choice raised from the
    # stiffness it needs: 500s.
    with service_client(tmp_path, learner=real_learner(tmp_path)) as client:
        r = client.post("/v1/worlds", json={"spec": resting_box(dt, method), "solver": solver})
        assert r.status_code == 422 and r.json()["field"] == "spec.dt", r.text
        assert client.get("/v1/worlds").json()["worlds"] == []


@pytest.mark.parametrize("method", ["box2d-lite", "soft-step"])
def test_a_microsecond_step_is_admitted_and_steps(tmp_path, method):
    with service_client(tmp_path, learner=real_learner(tmp_path)) as client:
        r = client.post("/v1/worlds", json={"spec": resting_box(MIN_DT, method), "solver": "hybrid"})
        assert r.status_code == 201, r.text
        stepped = client.post(f"{r.headers['location']}/step", json={"steps": 20})
        assert stepped.status_code == 200 and stepped.json()["finite"] is True
