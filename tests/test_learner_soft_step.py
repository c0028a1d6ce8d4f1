"""The learner over soft-step: teacher recording, the per-substep hybrid, its shipped model."""
import functools

import numpy as np
import pytest

from engine.options import SoftStepOptions
from engine import World
from engine.catalog import scene_dict
from engine.scene import scene_from_dict
from bench.hard_cases import SUITE, case_scene, measure, run_case
from engine.solvers import soft_step as soft_method
from learner import gate, soft_data, soft_features, soft_solvers
from learner.buffer import DeferralBuffer
from learner.defaults import default_model_dir
from learner.model import load_model
from learner.registry import ModelRegistry
from learner.factory import make_solver, solver_for_cli
from learner_helpers import fresh_copy


def soft(name, params=None, **options):
    data = scene_dict(name, params)
    data["solver"] = {"method": "soft-step", **options}
    return scene_from_dict(data)


@functools.lru_cache(maxsize=None)
def shipped(method):
    return load_model(default_model_dir(method))


def run_both(scene, solver, steps):
    plain, other = World(scene), World(scene, solver=solver)
    stats = [other.step() for _ in range(steps)]
    plain.step(steps)
    return plain, other, stats


def same_state(a, b):
    return all(np.array_equal(x, y) for x, y in ((a.pos, b.pos), (a.angle, b.angle), (a.vel, b.vel),
                                                  (a.angvel, b.angvel)))


def test_recording_the_teacher_leaves_the_trajectory_alone():
    scene = soft("bomb_stack", {"x": 0.7})
    recorder = soft_data.SoftTeacherRecorder(soft_features.SoftFeatureSpec())
    plain, recorded, _ = run_both(scene, recorder, 90)
    assert same_state(plain, recorded)
    rows = recorder.rows
    assert len(rows) > 4 * 60  # one batch per substep once the bomb lands
    features = np.concatenate([r["features"] for r in rows])
    labels = np.concatenate([r["p_ref"] for r in rows])
    assert features.shape[1] == soft_features.SoftFeatureSpec().size and np.isfinite(features).all()
    assert (labels[:, [0, 2]] >= 0).all()  # the soft solve's impulses are admissible
    # The isolated solve is the teacher exactly for an arbiter that shares no body: the ground
    # contact of the lone box before the bomb arrives.
    first = rows[0]
    np.testing.assert_allclose(first["pk"][0], first["p_ref"][0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("sleep", [False, True])
def test_the_hybrid_deferring_everything_steps_bit_for_bit_like_soft_step(tmp_path, sleep):
    model = fresh_copy(shipped("soft-step"))
    model.info["gate"]["threshold"] = -1.0  # every prediction "uncertain"
    scene = soft("bomb_stack", {"x": -0.6}, **({"sleep": True} if sleep else {}))
    buffer = DeferralBuffer(tmp_path / "b.sqlite")
    steps = 300 if sleep else 80
    solver = make_solver("hybrid", scene, model, buffer, "soft stack")
    plain, hybrid = World(scene), World(scene, solver=solver)
    stats, substeps = [], []  # a step's substeps follow its stacks (soft_step.required_stiffness)
    for _ in range(steps):
        stats.append(hybrid.step())
        substeps.append(hybrid.method.substeps)
    plain.step(steps)
    assert same_state(plain, hybrid)
    awake = [(s, n) for s, n in zip(stats, substeps) if "learned" in s]
    assert awake and sum(s["learned"] for s, _ in awake) == 0
    for s, n in awake:
        # Counts are arbiter solves, summed over the substeps; the reasons are the step's.
        assert s["deferred"] == sum(s["deferral_reasons"].values())
        assert s["deferral_reasons"]["inadmissible"] == s["deferral_reasons"]["method_mismatch"] == 0
        assert s["deferred"] == s["arbiters"] - n * s.get("asleep", 0)
    solver.flush()
    cases = buffer.load("soft-step", soft_features.SoftFeatureSpec().key)
    assert len(cases["id"]) > 0 and "uncertain" in set(cases["reason"]) <= {"uncertain", "out_of_domain"}
    assert (cases["label"][:, [0, 2]] >= 0).all() and cases["features"].shape[1] == soft_features.SoftFeatureSpec().size
    if sleep:
        assert any(s.get("asleep") for s in stats), "the stack should fall asleep"


def test_a_box2d_lite_model_is_never_used_on_a_soft_step_world():
    model = fresh_copy(shipped("box2d-lite"))
    model.forward = None  # would raise if called
    scene = soft("bomb_box", {"x": 2.0})
    plain, hybrid, stats = run_both(scene, make_solver("hybrid", scene, model), 60)
    assert same_state(plain, hybrid)
    assert sum(s["deferral_reasons"]["method_mismatch"] for s in stats) == sum(s["arbiters"] for s in stats) > 0


def test_the_soft_step_model_is_never_used_on_a_box2d_lite_world():
    from engine import load_scene

    model = fresh_copy(shipped("soft-step"))
    model.forward = None
    scene = load_scene("bomb_box", {"x": 2.0})
    plain, hybrid, stats = run_both(scene, make_solver("hybrid", scene, model), 60)
    assert same_state(plain, hybrid)
    assert sum(s["deferral_reasons"]["method_mismatch"] for s in stats) == sum(s["arbiters"] for s in stats) > 0
    with pytest.raises(ValueError):
        make_solver("learned", soft("bomb_box"), shipped("box2d-lite"))


def test_other_soft_step_options_are_out_of_the_models_domain():
    model = fresh_copy(shipped("soft-step"))
    model.forward = None
    scene = soft("bomb_box", {"x": 1.0}, substeps=SoftStepOptions().substeps // 2)
    plain, hybrid, stats = run_both(scene, make_solver("hybrid", scene, model), 40)
    assert same_state(plain, hybrid)
    assert sum(s["deferral_reasons"]["out_of_domain"] for s in stats) == sum(s["arbiters"] for s in stats) > 0


def test_the_shipped_soft_step_model_is_installed_loaded_and_used(tmp_path):
    assert (default_model_dir("soft-step") / "weights.npz").stat().st_size < 200_000
    model = shipped("soft-step")
    assert model.method == "soft-step" and soft_features.spec_of(model) == soft_features.SoftFeatureSpec()
    registry = ModelRegistry(tmp_path / "registry")
    registry.ensure_default()
    assert registry.active_version() == "v0000-box2d-lite-default"
    assert registry.load_for_method("soft-step").version == "v0000-soft-step-default"
    assert registry.load_for_method("box2d-lite").version == "v0000-box2d-lite-default"
    scene = soft("bomb_box", {"x": 1.5})
    solver = make_solver("hybrid", scene, registry)  # the registry's model for the scene's method
    assert isinstance(solver, soft_solvers.SoftStepHybridSolver) and solver.model_version == "v0000-soft-step-default"
    world = World(scene, solver=solver)
    learned = sum(world.step()["learned"] for _ in range(120))
    assert learned > 0 and world.is_finite()
    cli = solver_for_cli("hybrid", scene)
    assert cli.model.method == "soft-step" and cli.model.version == "soft-step-default"


def test_the_learned_solver_over_soft_step_applies_admissible_impulses():
    scene = soft("bomb_stack", {"x": 0.4})
    world = World(scene, solver=make_solver("learned", scene, shipped("soft-step")))
    for _ in range(60):
        stats = world.step()
        assert stats["learned"] == stats["arbiters"] and stats["deferred"] == 0
    assert world.is_finite()


def test_stack_depth_counts_the_tallest_column_of_each_island():
    world = World(soft("tall_stack_30", {"gap": 0.0}))
    world.step()
    arb = world.arbiters
    assert (soft_features.stack_depth(arb.body1, arb.body2, world.inv_mass) == 30).all()
    world = World(soft("pyramid_5"))
    world.step(60)
    arb = world.arbiters
    assert soft_features.stack_depth(arb.body1, arb.body2, world.inv_mass).max() == 5


# Every category of the suite but the slow 20-row pyramid; bullet_200 is one the hybrid learns in.
FAST = ["tall_stack_30", "heavy_on_light_1000", "heavy_plank_200", "bullet_200", "overlap_25", "plates_5",
        "hanging_chain_30"]
BY_NAME = {case.label: case for case in SUITE}


@pytest.mark.parametrize("name", FAST)
def test_the_hybrid_over_soft_step_passes_the_hard_case(name):
    case = BY_NAME[name]
    scene = case_scene(case, "soft-step")
    solver = make_solver("hybrid", scene, shipped("soft-step"))
    checks, out = measure(run_case(scene, solver=solver), case.category)
    assert all(checks.values()), (checks, out, solver.totals)
    if name == "bullet_200":
        assert solver.totals["learned"] > 0


def test_a_tiny_soft_step_dataset_trains_a_soft_step_model():
    data = soft_data.generate(soft_data.PRESETS["tiny"])
    assert data.manifest["method"] == "soft-step" and set(data.families()) >= {"scenario1", "hard"}
    model = soft_data.train(data, {"max_epochs": 2, "hidden": [8]}, show_progress=False)
    assert model.method == "soft-step" and model.info["soft_step"]["options"]["substeps"] == SoftStepOptions().substeps
    assert model.info["features"]["kind"] == "soft-step"
    assert model.forward(data["features"][:5]).shape == (5, 5, 4) and 0.0 <= model.threshold


def test_the_chaos_envelope_of_soft_step_takes_one_substep_away():
    from bench.tracking import one_notch_fewer, one_notch_more

    scene = soft("bomb_box", substeps=6)
    assert one_notch_fewer(scene).solver == SoftStepOptions(substeps=5)
    default = SoftStepOptions().substeps
    assert one_notch_more(soft("bomb_box")).solver.substeps == default + 1
