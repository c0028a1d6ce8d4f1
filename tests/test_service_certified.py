"""Certified worlds over HTTP: their steps' passes are counted, budgeted and exported."""
from engine import World
from engine.catalog import scene_dict
from engine.scene import scene_from_dict
from service_helpers import metric, service_client


def certified_spec(name, params=None, **options):
    spec = scene_dict(name, params)
    spec["solver"] = {"method": "box2d-lite", "certify": True, **options}
    return spec


def test_a_certified_world_reports_its_passes_as_the_engine_counts_them(tmp_path):
    spec = certified_spec("bomb_stack", {"x": 0.9})
    engine_world = World(scene_from_dict(spec))
    passes = uncertified = 0
    for _ in range(70):
        stats = engine_world.step()
        passes += stats["passes"]
        uncertified += stats["uncertified"]
    with service_client(tmp_path) as client:
        created = client.post("/v1/worlds", json={"spec": spec, "solver": "analytic"})
        assert created.status_code == 201, created.text
        stepped = client.post(f"/v1/worlds/{created.json()['world_id']}/step", json={"steps": 70}).json()
        assert (stepped["stats"]["passes"], stepped["stats"]["uncertified"]) == (passes, uncertified)
        assert stepped["state"]["position"] == engine_world.state()["position"]
        # Work counts the passes the steps ran, not the cap they could have reached.
        assert stepped["stats"]["work"] < 70 * (engine_world.n_bodies + 1000 * stepped["stats"]["arbiters"])
        text = client.get("/metrics").text
        assert metric(text, "hybrid_impulse_contact_passes_total", solver="analytic") == passes
        assert metric(text, "hybrid_impulse_arbiters_uncertified_total", solver="analytic") == uncertified
        # A plain world's totals carry no passes.
        plain = client.post("/v1/worlds", json={"scene": "bomb_box", "solver": "analytic"}).json()
        assert client.post(f"/v1/worlds/{plain['world_id']}/step", json={"steps": 3}).json()["stats"]["passes"] is None


def test_a_certified_world_is_admitted_by_its_pass_cap(tmp_path):
    # overlap_25 starts with its boxes touching: its candidate pairs times the 1000-pass cap are
    # over a 20 000 pair-pass budget, and with a cap of 100 they fit.
    with service_client(tmp_path, max_step_work=20_000) as client:
        refused = client.post("/v1/worlds", json={"spec": certified_spec("overlap_25"), "solver": "analytic"})
        assert refused.status_code == 422 and refused.json()["error"] == "over_budget"
        admitted = client.post("/v1/worlds", json={"spec": certified_spec("overlap_25", max_iterations=100),
                                                   "solver": "analytic"})
        assert admitted.status_code == 201, admitted.text
