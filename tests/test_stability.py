"""METRICS.md section 5 on a fast subset of the hard-case suite, and the criteria themselves."""
import argparse

import numpy as np
import pytest

from engine import load_scene
from bench.method_compare import compare_scene
from bench.hard_cases import CATEGORIES, CRITERIA_OF, SUITE, HardCase, evaluate_case, settled_heights

# A few seconds each at most, every category but the 20-row pyramid (the bench runs it).
FAST = ["tall_stack_30", "heavy_on_light_1000", "heavy_plank_200", "bullet_200", "overlap_25",
        "plates_5", "hanging_chain_30"]
BY_NAME = {case.label: case for case in SUITE}


def test_the_suite_covers_every_category_of_metrics_section_5():
    assert {case.category for case in SUITE} == set(CATEGORIES)
    for case in SUITE:
        load_scene(case.name, case.params)  # every case is a catalog scene


@pytest.mark.parametrize("name", FAST)
def test_soft_step_passes_the_hard_case(name):
    checks, out = evaluate_case(BY_NAME[name], "soft-step")
    assert set(checks) == set(CRITERIA_OF[BY_NAME[name].category])
    assert all(checks.values()), (checks, out)


@pytest.mark.parametrize("name, criterion", [
    ("bullet_200", "no_tunnel"), ("plates_5", "thickness"), ("heavy_on_light_1000", "heavy"),
    ("tall_stack_30", "stack"), ("hanging_chain_30", "chain"),
])
def test_box2d_lite_fails_where_expected(name, criterion):
    """The criteria can fail: Box2D-Lite's method fails these (METRICS.md expects it)."""
    checks, _ = evaluate_case(BY_NAME[name], "box2d-lite")
    assert not checks[criterion]


def test_settled_heights_close_every_gap():
    settled = settled_heights(load_scene("pyramid_20"))
    assert settled.max() == pytest.approx(19.5)  # 20 rows of 1 m boxes on the ground at y = 0
    stack = settled_heights(load_scene("tall_stack_10"))  # 5 cm gaps in the scene
    np.testing.assert_allclose(stack[1:], np.arange(10) + 0.5)


def test_a_sinking_stack_fails_the_stack_criterion():
    """Soft contacts 10x softer sag a 30-box stack by far more than 0.3 m."""
    checks, out = evaluate_case(BY_NAME["tall_stack_30"], "soft-step", {"contact_hertz": 6.0}, seconds=5.0)
    assert not checks["stack"] and out["height_lost"] > 0.3


def test_soft_step_stays_near_box2d_lite_on_a_settling_bomb():
    """Both rest the bomb on the box, within 5 cm; at step 60 box2d-lite's bomb is in the air,
    bounced off by its position correction out of a deep first-contact penetration, while
    soft-step's speculative contact stopped it on the box."""
    d = compare_scene("bomb_box_0", 300, (60, 300))
    assert d["both_stable"]
    early, late = d["rows"]
    assert early["diff"] > 0.5 and early["dy"] == pytest.approx(early["diff"], rel=0.05)
    assert late["diff"] < 0.05 and late["within"]
    assert late["rounding"] > 0.0 and late["envelope"] == max(late["iterations"], late["rounding"])


def test_a_comparison_counts_only_where_both_are_stable():
    """box2d-lite's bomb drives the light stack through the ground, flinging boxes far faster
    than any fall in the scene allows, so that scene is not one where both are stable."""
    d = compare_scene("bomb_stack_0", 120, (120,))
    assert d["soft_stable"] and not d["lite_stable"] and not d["both_stable"]
    lite = d["checks"]["box2d-lite"]
    assert not lite["speed_bound"] and not lite["on_ground"] and lite["finite"]


def test_the_compare_bench_prints_checkpoints_and_the_verdict(capsys):
    from bench import stability_table as stability

    parser = argparse.ArgumentParser()
    stability.add_arguments(parser)
    assert stability.run(parser.parse_args(["--compare", "--cases", "bomb_box_0"])) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.startswith("bomb_box_0 ")]
    assert [int(r[1]) for r in rows] == [60, 180, 600, 1200]
    assert "box2d-lite stable; soft-step stable" in out and "within 0.05 m" in out
    assert stability.run(parser.parse_args(["--compare", "--cases", "nope"])) == 2
    # Any soft-step option can be compared, checked as a scene's solver block is.
    assert stability.run(parser.parse_args(["--compare", "--cases", "bomb_box_0", "--soft", "linear_slop=0.01"])) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines() if line.startswith("bomb_box_0 ")]
    assert float(rows[-1][2]) < 0.008  # box2d-lite's slop: the bomb rests as low as box2d-lite's
    for bad in ("linear_slop=-1", "nope=1", "linear_slop"):
        assert stability.run(parser.parse_args(["--compare", "--soft", bad])) == 2


def test_the_bench_prints_a_row_per_case_and_method(capsys):
    from bench import stability_table as stability

    parser = argparse.ArgumentParser()
    stability.add_arguments(parser)
    assert stability.run(parser.parse_args(["--cases", "bullet_50", "--seconds", "2"])) == 0
    out = capsys.readouterr().out
    assert "bullet_50" in out and "box2d-lite" in out and "soft-step: 1 of 1" in out
    assert stability.run(parser.parse_args(["--cases", "nope"])) == 2


def test_a_jittered_tall_stack_holds_with_eight_substeps():
    """Springs stiffen with the substep rate: 8 substeps keep uneven loads from tilting it."""
    checks, out = evaluate_case(BY_NAME["tall_stack_30_jitter"], "soft-step", {"substeps": 8})
    assert all(checks.values()), (checks, out)


def test_contact_stiffness_follows_the_substeps():
    from engine import World
    from bench.hard_cases import case_scene
    from engine.solvers.soft_substeps import soft_coefficients

    for substeps in (4, 8):
        world = World(case_scene(BY_NAME["tall_stack_20"], "soft-step", {"substeps": substeps}))
        h = world.method.h
        hertz = 0.25 / h  # a quarter of the substep rate
        np.testing.assert_allclose(world.method.contact_soft, soft_coefficients(hertz, 10.0, h))
        np.testing.assert_allclose(world.method.joint_soft, soft_coefficients(2 * hertz, 10.0, h))


def test_the_cost_bench_prints_both_methods_and_their_ratio_per_scene(capsys):
    from bench import stability_table as stability

    assert stability.cost(("pyramid_4", "tall_stack_5"), warmup=2, repeats=3, steps=2) == 0
    lines = capsys.readouterr().out.splitlines()
    for scene in ("pyramid_4", "tall_stack_5"):
        assert any(line.startswith(f"{scene} box2d-lite") for line in lines)
        assert any(line.startswith(f"{scene} soft-step") and "us/step" in line for line in lines)
        assert any(line.startswith(f"{scene} soft-step / box2d-lite:") and "substeps" in line for line in lines)
