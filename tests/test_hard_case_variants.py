"""Issue 17: seeded hard-case variants of every METRICS.md section 5 category, a fast subset."""
import argparse

import numpy as np
import pytest

from bench.hard_case_variants import JITTER, evaluate_variant, variant, variant_scene
from bench.hard_cases import CATEGORIES, CRITERIA_OF, PUSH_SPEED_LIMIT
from engine.options import SoftStepOptions
from engine.solvers.soft_stages import island_push_limits

SEEDS = range(3)


def _dynamic(v):
    return [b for b in v.data["bodies"] if b["mass"] is not None]


def test_a_seed_always_builds_the_same_scene_and_seeds_differ():
    for category in CATEGORIES:
        assert variant(category, 7).data == variant(category, 7).data
        assert variant(category, 7).data != variant(category, 8).data
        variant_scene(variant(category, 7))  # a valid impulse-scene/1 scene
    with pytest.raises(ValueError):
        variant("nope", 0)


def test_the_variants_span_the_ranges_of_issue_17():
    columns, ratios, speeds, plates, rows, loads = [], [], [], [], [], []
    for seed in range(50):
        stack = _dynamic(variant("tall stack", seed))
        columns.append(len(stack))
        assert all(0.5 <= s <= 2.0 for b in stack for s in b["size"])
        assert all(abs(b["position"][0]) <= JITTER for b in stack)
        masses = [b["mass"] for b in _dynamic(variant("mass ratio", seed))]
        ratios.append(max(masses) / min(masses))
        bullet = max(_dynamic(variant("bullet", seed)), key=lambda b: np.hypot(*b["velocity"]))
        speeds.append(np.hypot(*bullet["velocity"]))
        plates.append(min(min(b["size"]) for b in _dynamic(variant("plates", seed))))
        rows.append(int((np.sqrt(8 * len(_dynamic(variant("pyramid", seed))) + 1) - 1) / 2))
        chain = _dynamic(variant("joint chain", seed))
        loads.append(chain[-1]["mass"] / chain[0]["mass"])
    assert 20 <= min(columns) and max(columns) <= 60 and max(columns) - min(columns) > 25
    assert 10 <= min(ratios) * 1.0001 and max(ratios) <= 1000 * 1.0001 and max(ratios) > 300
    assert 50 <= min(speeds) and max(speeds) <= 300 and max(speeds) > 250
    assert 0.02 <= min(plates) and max(plates) <= 0.05
    assert 20 <= min(rows) and max(rows) <= 30
    assert 10 <= min(loads) * 1.0001 and max(loads) <= 300 * 1.0001
    kinds = {variant("overlap", s).kind.split()[0] for s in range(50)}
    assert kinds == {"column", "pile"}


@pytest.mark.parametrize("category", CATEGORIES)
def test_soft_step_holds_a_fast_seeded_subset(category):
    passed = []
    for seed in SEEDS:
        checks, out = evaluate_variant(variant(category, seed), "soft-step", seconds=10.0)
        assert set(checks) == set(CRITERIA_OF[category])
        assert checks["finite"], (seed, out)
        passed.append(all(checks.values()))
    assert all(passed), passed


def test_overlapping_columns_separate_gently_and_the_criterion_bites():
    v = next(variant("overlap", s) for s in range(50) if variant("overlap", s).kind.startswith("column of 9"))
    checks, out = evaluate_variant(v, "soft-step", seconds=3.0)
    assert checks["gentle"] and out["push_excess"] < 0.0, out
    assert out["peak_speed"] <= PUSH_SPEED_LIMIT
    # Without a push-out limit the column's push-outs add up: its top flies off.
    checks, out = evaluate_variant(v, "soft-step", {"max_push_speed": 1000.0}, seconds=3.0)
    assert not checks["gentle"] and out["push_excess"] > 1.0


def test_push_limits_divide_by_the_island_depth():
    # ground 0, a column 1-2-3 on it, a free pair 4-5 touching nothing static
    body1 = np.array([0, 1, 2, 4])
    body2 = np.array([1, 2, 3, 5])
    inv_mass = np.array([0.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    out = np.empty(4)
    island_push_limits(body1, body2, inv_mass, 3.0, out)
    np.testing.assert_allclose(out, [1.0, 1.0, 1.0, 3.0])


def test_the_random_bench_prints_rates_and_failing_seeds(capsys):
    from bench import stability_table as stability

    parser = argparse.ArgumentParser()
    stability.add_arguments(parser)
    args = ["--random", "2", "--seed", "5", "--categories", "overlap", "--seconds", "2"]
    assert stability.run(parser.parse_args(args)) == 0
    out = capsys.readouterr().out
    lines = [line.split() for line in out.splitlines() if line.startswith("box2d-lite") or line.startswith("soft-step")]
    assert ["soft-step", "overlap", "2/2", "100%", "-"] in lines
    assert any(row[:2] == ["box2d-lite", "overlap"] and row[2] != "2/2" and "5(" in " ".join(row) for row in lines)
    for bad in (["--random", "0"], ["--random", "1", "--categories", "nope"]):
        assert stability.run(parser.parse_args(bad)) == 2


def test_substeps_follow_what_the_stacks_need():
    from engine import World
    from engine.catalog import solver_scene
    base = SoftStepOptions().substeps
    pyramid = World(solver_scene("pyramid_20", "soft-step"))
    pyramid.step(60)
    assert pyramid.method.substeps == base  # no column of single supports: the cost stays
    used = []
    for boxes in (10, 40):
        column = World(solver_scene(f"tall_stack_{boxes}", "soft-step", None, {"gap": 0.0}))
        column.step(5)
        used.append(column.method.substeps)
    assert base <= used[0] < used[1] <= SoftStepOptions().max_substeps
    # The limit holds, and a max_substeps at the base turns the adaptation off.
    for options, most in (({"max_substeps": 6}, 6), ({"max_substeps": base}, base)):
        column = World(solver_scene("tall_stack_40", "soft-step", options, {"gap": 0.0}))
        column.step(5)
        assert column.method.substeps == most


def test_required_stiffness_grows_with_a_column_s_height():
    from engine import World
    from engine.catalog import solver_scene
    from engine.solvers.soft_substeps import required_stiffness

    need = []
    for boxes in (10, 20, 40):
        w = World(solver_scene(f"tall_stack_{boxes}", "soft-step", None, {"gap": 0.0}))
        w.step(1)
        a = w.arbiters
        need.append(required_stiffness(a.body1, a.body2, a.count, a.normal, a.pn, w.half, w.angle, w.inv_mass,
                                       w.inv_inertia, w.method.h, 10.0, 0.1))
    # About N^3 for a column of N unit boxes (g N^3 / s, as Greenhill's law of a column).
    assert 6.0 < need[1] / need[0] < 10.0 and 6.0 < need[2] / need[1] < 10.0


def test_a_capped_push_out_still_resists_a_tilt():
    from engine.solvers.soft_lanes import contact_bias

    h, slop, push, rate = 1 / 240, 0.001, 0.5, 17.0
    # Both points deep past the cap: the deeper pushes at the cap, the shallower less by rate x 1 cm.
    deep, shallow = contact_bias(-0.30, -0.30, True, h, slop, push, rate), contact_bias(-0.29, -0.30, True, h, slop,
                                                                                          push, rate)
    assert deep == -push and shallow == pytest.approx(-push + rate * 0.01)
    # Below the cap, and for the relax passes and speculative points, the bias is as before.
    assert contact_bias(-0.01, -0.011, True, h, slop, push, rate) == pytest.approx(rate * (-0.01 + slop))
    assert contact_bias(-0.2, -0.3, False, h, slop, push, rate) == 0.0
    assert contact_bias(0.01, -0.3, True, h, slop, push, rate) == pytest.approx(0.01 / h)
    # A point far shallower than the deepest never gets an approaching bias.
    assert contact_bias(-0.002, -0.5, True, h, slop, push, rate) <= 0.0


def test_a_column_of_overlapping_boxes_separates_and_stays_standing():
    # Seed 3: nine boxes at 42 %; with both points of each arbiter capped alike it separated
    # gently, then toppled after about 8 s and fell at 12 m/s.
    v = variant("overlap", 3)
    assert v.kind == "column of 9 at 42 %"
    checks, out = evaluate_variant(v, "soft-step", seconds=12.0)
    assert all(checks.values()), (checks, out)
    assert out["peak_speed"] < PUSH_SPEED_LIMIT


def test_a_bullet_that_passes_a_box_s_edge_between_two_steps_is_swept():
    # Seed 6: 193 m/s at -11 deg, above the box when a step begins and past it when it ends.
    v = variant("bullet", 6)
    checks, _ = evaluate_variant(v, "soft-step", seconds=0.5)
    assert checks["no_tunnel"]
    checks, _ = evaluate_variant(v, "soft-step", {"sweep": False}, seconds=0.5)
    assert not checks["no_tunnel"]


def test_the_sweep_puts_a_fast_body_back_before_the_box_it_would_pass():
    from engine.solvers.soft_sweep import box_separation, sweep_fast_bodies

    assert box_separation(0.0, 0.0, 0.0, 1.0, 1.0, 3.0, 0.0, 0.0, 0.5, 0.5) == pytest.approx(1.5)
    assert box_separation(0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.5, 0.5) == pytest.approx(-0.5)
    # Rotated by 45 degrees, the square's corner reaches sqrt(2) along x.
    assert box_separation(0.0, 0.0, np.pi / 4, 1.0, 1.0, 3.0, 0.0, 0.0, 0.5, 0.5) == pytest.approx(1.5 - (np.sqrt(2) - 1))
    # A 0.1 m box moves 4 m along x in a step, through a unit box at x = 2 it has no contact with.
    half = np.array([[1.0, 1.0], [0.05, 0.05]])
    inv_mass = np.array([0.0, 1.0])
    pos0 = np.array([[2.0, 0.0], [-1.0, 0.0]])
    angle0 = np.zeros(2)
    none = np.zeros(0, dtype=np.int64)
    pos, angle = np.array([[2.0, 0.0], [3.0, 0.0]]), np.zeros(2)
    assert sweep_fast_bodies(pos0, angle0, pos, angle, half, inv_mass, none, none, none) == 1
    assert pos[1, 0] == pytest.approx(0.95, abs=1e-5) and pos[1, 0] < 0.95
    # With a contact between the two, or a slow body, nothing moves.
    pos = np.array([[2.0, 0.0], [3.0, 0.0]])
    assert sweep_fast_bodies(pos0, angle0, pos, angle, half, inv_mass, np.array([0]), np.array([1]),
                             np.array([1])) == 0
    assert pos[1, 0] == 3.0
    pos = np.array([[2.0, 0.0], [-0.96, 0.0]])
    assert sweep_fast_bodies(pos0, angle0, pos, angle, half, inv_mass, none, none, none) == 0
