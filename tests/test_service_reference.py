"""Over HTTP, the engine still matches the C++ Box2D-Lite recordings: 60 one-step requests per
recording (up to its horizon, see test_reference.py), positions and rotations within 1e-6."""
import numpy as np
import pytest

from conftest import reference_files
from engine.scene import read_json
from service_helpers import service_client
from test_reference import horizon

STEPS = 60
FILES = reference_files()


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with service_client(tmp_path_factory.mktemp("data")) as c:
        yield c


def _spec(recording):
    return {k: v for k, v in recording.items() if k not in ("frames", "steps", "source", "description")}


@pytest.mark.parametrize("path", FILES, ids=[p.name.split(".")[0] for p in FILES])
@pytest.mark.parametrize("source", ["spec", "catalog"])
def test_sixty_steps_over_http_match_the_recording(client, reference_dir, path, source):
    recording = read_json(path)
    body = {"spec": _spec(recording)} if source == "spec" else {"scene": recording["name"]}
    created = client.post("/v1/worlds", json={**body, "solver": "analytic"})
    assert created.status_code == 201, created.text
    url = f"/v1/worlds/{created.json()['world_id']}/step"
    last = min(STEPS, horizon(recording["name"]))
    for frame in recording["frames"][:last]:
        r = client.post(url, json={"steps": 1}).json()
        assert r["step"] == frame["step"]
        pos_err = np.abs(np.array(r["state"]["position"]) - np.array(frame["position"])).max()
        rot_err = np.abs(np.array(r["state"]["rotation"]) - np.array(frame["rotation"])).max()
        assert pos_err <= 1e-6 and rot_err <= 1e-6, f"step {frame['step']}: {pos_err:.2e} m, {rot_err:.2e} rad"
        assert r["contacts"] == frame["contacts"]
