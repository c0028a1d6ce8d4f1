"""`bench speed-vs-error`: the Pareto front, the warm-start solver, whole-step teacher forcing,
the hybrid's threshold, and the report's JSON shape and coverage on a tiny run (no timings
are asserted)."""
import copy
import dataclasses
import json

import numpy as np
import pytest

from engine import World, load_scene
from engine.solvers.box2d_lite import Box2DLiteSolver
from bench import report
from learner.defaults import default_model_dir
from bench.teacher_forcing import summarise_teacher_forced, teacher_forced, teacher_forced_steps
from learner.model import EnsembleModel, load_model
from learner.factory import make_solver


@pytest.fixture(scope="module")
def model():
    return load_model(default_model_dir("box2d-lite"))


def constant_model(model, offset=0.0, members=3):
    """A real ensemble whose every member predicts `offset` tolerance scales over the K-pass
    impulses (0: the K-pass impulses themselves): zero weights, the offset as the bias."""
    n_features = model.spec.size
    info = copy.deepcopy(model.info)
    info["architecture"]["activation"] = "relu"
    info["version"] = "constant"
    return EnsembleModel([np.zeros((members, n_features, 4))], [np.full((members, 4), float(offset))], info)


# ------------------------------------------------------------------------ Pareto


def test_pareto_front_keeps_exactly_the_undominated_points_fastest_first():
    points = [(10.0, 1.0), (5.0, 2.0), (20.0, 0.5), (12.0, 1.5), (5.0, 3.0), (1.0, 9.0),
              (20.0, 0.5), (3.0, float("nan")), (None, 0.1), (30.0, float("inf"))]
    front = report.pareto_front(points)
    # (12, 1.5) loses to (10, 1); (5, 3) to (5, 2); equal points do not dominate each other.
    assert front == [5, 1, 0, 2, 6]
    assert report.pareto_front([]) == []
    assert report.pareto_front([(1.0, 1.0)]) == [0]


def test_pareto_fronts_are_per_scene_and_method():
    rows = [{"scene": s, "method": m, "config": f"{s}-{m}-{t}", "us_per_step": t, "error": e}
            for s in ("a", "b") for m, t, e in (("box2d-lite", 1.0, 5.0), ("box2d-lite", 2.0, 6.0),
                                                ("soft-step", 3.0, 9.0), ("soft-step", 4.0, 1.0))]
    fronts = report.mark_pareto(rows)
    # soft-step's slow-but-worse point would be dominated by box2d-lite's, but their errors are
    # against different references, so each method keeps its own front.
    assert fronts["a"] == {"box2d-lite": ["a-box2d-lite-1.0"], "soft-step": ["a-soft-step-3.0", "a-soft-step-4.0"]}
    assert [r["pareto"] for r in rows[:4]] == [True, False, True, True]


# ------------------------------------------------------------------- warm start


def test_warm_start_with_a_zero_correction_is_k_plus_n_analytic_iterations(model):
    """The prediction is the warm start of the extra passes: predicting the K-iteration impulses
    leaves exactly the analytic solve with K + n iterations, bit for bit."""
    scene = load_scene("bomb_stack", {"x": 0.725})
    zero = constant_model(model)
    for n in (1, 2):
        plain = World(scene, solver=Box2DLiteSolver(iterations=model.spec.k_iterations + n))
        warm = World(scene, solver=make_solver("warm-start", scene, zero, iterations=n))
        for _ in range(90):
            plain.step()
            stats = warm.step()
        assert np.array_equal(plain.pos, warm.pos) and np.array_equal(plain.vel, warm.vel)
        assert np.array_equal(plain.arbiters.pn, warm.arbiters.pn)
        assert stats["learned"] == warm.arbiters.body1.shape[0] > 0 and stats["deferred"] == 0


def test_warm_start_passes_pull_a_wrong_prediction_towards_the_solution(model):
    """A model off by 3 tolerance scales everywhere: with no pass after it the error stays,
    analytic passes after it remove it a part at a time, and every impulse ends admissible.
    (Two passes at a time: sequential impulses shrink the impulse error, not each pass's RMS
    velocity error; with K = 8 under it, the first pass alone moved that by +0.8 %.)"""
    scene = load_scene("bomb_stack", {"x": 0.725})
    wrong = constant_model(model, offset=3.0)
    reference = dataclasses.replace(scene, iterations=100)
    configs = {}
    for n in (0, 2, 4):
        configs[f"+{n}"] = (scene, make_solver("warm-start", scene, wrong, iterations=n))
    out = summarise_teacher_forced(teacher_forced_steps(reference, configs, 90))
    err = {name: m["one_step"]["dv_rms"] for name, m in out.items()}
    assert err["+4"] < err["+2"] < err["+0"]
    world = World(scene, solver=make_solver("warm-start", scene, wrong, iterations=1))
    for _ in range(60):
        world.step()
        arb = world.arbiters
        used = np.arange(2)[None, :] < arb.count[:, None]
        assert (arb.pn[used] >= 0).all()
        assert (np.abs(arb.pt[used]) <= (arb.friction[:, None] * arb.pn)[used] + 1e-12).all()


def test_warm_start_rejects_what_it_cannot_run(model):
    scene = load_scene("bomb_box")
    with pytest.raises(ValueError, match="needs a model"):
        make_solver("warm-start", scene, None)
    with pytest.raises(ValueError, match="iterations"):
        make_solver("warm-start", scene, model, iterations=-1)
    soft = constant_model(model)
    soft.info["method"] = "soft-step"
    with pytest.raises(ValueError, match="soft-step"):
        make_solver("warm-start", scene, soft)


# ---------------------------------------------------- teacher forcing, the gate


def test_whole_step_teacher_forcing_equals_the_solver_seams(model):
    """For box2d-lite, stepping from the reference's state is teacher forcing at the seam."""
    scene = load_scene("bomb_stack", {"x": -0.525})
    seam = summarise_teacher_forced(teacher_forced(
        scene, {"hybrid": make_solver("hybrid", scene, model), "four": Box2DLiteSolver(iterations=4)}, 80))
    steps = summarise_teacher_forced(teacher_forced_steps(
        scene, {"hybrid": (scene, make_solver("hybrid", scene, model)),
                "four": (scene, Box2DLiteSolver(iterations=4))}, 80))
    assert steps == seam
    assert seam["four"]["prediction_rate"] < 1.0 and "hybrid" in seam["hybrid"]


def test_soft_step_configurations_compare_velocities_against_more_substeps():
    from engine.catalog import scene_dict
    from engine.scene import scene_from_dict

    def soft(n):
        data = scene_dict("bomb_box", {"x": 0.3})
        data["solver"] = {"method": "soft-step", "substeps": n}
        return scene_from_dict(data)

    out = summarise_teacher_forced(teacher_forced_steps(
        soft(16), {n: (soft(n), None) for n in (1, 4, 16)}, 60, compare_impulses=False))
    assert out[16]["one_step"]["dv_max"] == 0.0  # the reference against itself, step by step
    assert out[1]["one_step"]["dv_rms"] > 0.0 and out[4]["one_step"]["dv_rms"] > 0.0
    assert out[4]["prediction_rate"] is None  # impulses over other substeps are not compared
    assert out[4]["arbiters"] == out[16]["arbiters"] > 0


def test_hybrid_threshold_moves_the_gate(model):
    scene = load_scene("bomb_stack", {"x": 0.725})
    plain = World(scene)
    # A threshold of zero trusts no prediction and a zero certificate keeps no answer: exactly
    # the analytic step.
    shut = World(scene, solver=make_solver("hybrid", scene, model, threshold=0.0, certificate=0.0))
    uncertain = {}
    for factor in (None, 100.0):
        options = {} if factor is None else {"threshold": factor * model.threshold,
                                             "velocity_cap": factor * model.velocity_cap}
        world = World(scene, solver=make_solver("hybrid", scene, model, **options))
        uncertain[factor] = sum(world.step()["deferral_reasons"]["uncertain"] for _ in range(90))
    for _ in range(90):
        plain.step()
        stats = shut.step()
        assert stats["learned"] == stats["converged"] == 0
    assert np.array_equal(plain.pos, shut.pos) and np.array_equal(plain.vel, shut.vel)
    # A looser gate sends more predictions on to the certificate.
    assert uncertain[100.0] < uncertain[None]
    with pytest.raises(ValueError, match="threshold"):
        make_solver("hybrid", scene, model, threshold=-1.0)
    with pytest.raises(ValueError, match="velocity_cap"):
        make_solver("hybrid", scene, model, velocity_cap=float("nan"))


# ---------------------------------------------------------------- a tiny report


def test_tiny_report_has_the_shape_and_every_configuration(model, tmp_path):
    settings = report.Settings(families=("scenario1", "hard"), launches=1, steps=35, repeats=1,
                               timing_launches=1, hard_case="bullet_50", stability_cases=("bullet_50",),
                               stability_seconds=0.25)
    result = report.build_report(settings, [model], show_progress=False)
    out = report.write_report(result, tmp_path / "r")
    data = json.loads((out / "speed_vs_error.json").read_text())
    assert isinstance(data["reference"], str) and "certified" in data["reference"]
    configs = [c.label for c in report.configurations([model])]
    assert len(configs) == 4 + 2 + 3 + 4 + 1 + 3 + 2
    for scene in ("bomb_box", "bullet_50"):
        rows = [r for r in data["rows"] if r["scene"] == scene]
        assert [r["config"] for r in rows] == configs
        assert {r["solver"] for r in rows} == set(report.SOLVER_KINDS)
        assert any(r["pareto"] for r in rows if r["method"] == "box2d-lite")
        assert any(r["pareto"] for r in rows if r["method"] == "soft-step")
        for r in rows:
            assert {"scene", "solver", "config", "us_per_step", "error", "prediction_rate", "deferral"} <= set(r)
            assert r["us_per_step"] > 0 and np.isfinite(r["error"]) and r["error"] >= 0
            if r["method"] == "box2d-lite":
                assert 0.0 <= r["prediction_rate"] <= 1.0
            else:
                assert r["prediction_rate"] is None
            if r["solver"] == "hybrid":
                assert 0.0 <= r["deferral"] <= 1.0
            elif r["solver"] in ("analytic", "soft-step"):
                assert r["deferral"] is None
            assert r["rollouts"] == 1 and r["rollout_step"] == 30
    # More iterations, less error: the analytic rows measure what they say.
    by = {r["config"]: r for r in data["rows"] if r["scene"] == "bomb_box"}
    assert by["box2d-lite 1 it"]["error"] > by["box2d-lite 10 it"]["error"] > by["certified"]["error"]
    assert by["soft-step 1 sub"]["error"] > by["soft-step 8 sub"]["error"]
    assert [row["case"] for row in data["stability"]["rows"]] == ["bullet_50"] * len(data["stability"]["passed"])
    text = (out / "speed_vs_error.md").read_text()
    assert "## Findings" in text and "## Stability" in text and "bullet_50" in text
    assert all(c in text for c in configs)
    assert (out / "speed_vs_error.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_findings_are_computed_from_the_numbers():
    def row(config, solver, us, error, pareto=False):
        return {"scene": "s", "method": "box2d-lite", "config": config, "solver": solver, "us_per_step": us,
                "error": error, "deferral": 0.1 if solver == "hybrid" else None, "pareto": pareto}

    rows = [row("box2d-lite 10 it", "analytic", 50.0, 0.01, True), row("adaptive 2-10 it", "analytic", 40.0, 0.02, True),
            row("hybrid x1", "hybrid", 30.0, 0.005, True), row("learned", "learned", 60.0, 0.5)]
    text = "\n".join(report.findings(rows))
    assert "on the Pareto front of 1 of 1 scene families (s)" in text
    assert "hybrid x1 (30 us/step, error 0.005 m/s, 10.0 % deferred) wins: faster and more accurate than " \
           "box2d-lite 10 it, adaptive 2-10 it" in text
    assert "hybrid x1 beats it" in text
    assert "learned (60 us/step, error 0.5 m/s) loses: box2d-lite 10 it, adaptive 2-10 it are faster" in text
    rows[2]["us_per_step"] = 70.0
    rows[2]["pareto"] = False
    text = "\n".join(report.findings(rows))
    assert "0 of 1 scene families (none)" in text and "no learned configuration beats it" in text


def test_findings_compare_a_learned_row_only_with_its_own_method():
    rows = [{"scene": "s", "method": "box2d-lite", "config": "box2d-lite 1 it", "solver": "analytic",
             "us_per_step": 1.0, "error": 0.001, "deferral": None, "pareto": True},
            {"scene": "s", "method": "soft-step", "config": "soft-step 4 sub", "solver": "soft-step",
             "us_per_step": 50.0, "error": 0.5, "deferral": None, "pareto": False},
            {"scene": "s", "method": "soft-step", "config": "learned (soft-step)", "solver": "learned",
             "us_per_step": 10.0, "error": 0.1, "deferral": 0.0, "pareto": True}]
    text = "\n".join(report.findings(rows))
    # box2d-lite 1 it is faster and closer to its own reference, but that is another reference.
    assert "learned (soft-step) (10 us/step, error 0.1 m/s) wins: faster and more accurate than soft-step 4 sub" in text
    assert "box2d-lite 1 it" not in text


def test_an_error_within_rounding_of_a_faster_one_is_not_a_win():
    """A hybrid deferring nearly everything equals its analytic method's error to rounding; the
    faster analytic configuration dominates it."""
    analytic, hybrid = (75.0, 0.31533252504977), (2560.0, 0.31533252465655)
    assert report.pareto_front([analytic, hybrid]) == [0]
    assert report.pareto_front([analytic, (2560.0, 0.30)]) == [0, 1]
