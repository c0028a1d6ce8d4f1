"""The learner's whole-step kernels (learner/learned_step.py: collide phase, solve and integrate in
one call) give bit for bit the results of the step made of separate calls, which calls the same
solve functions after the world's collide and pre-step."""
import dataclasses

import numpy as np
import pytest

from engine import World, load_scene
from engine.catalog import solver_scene
from learner.buffer import DeferralBuffer
from learner.defaults import default_model_dir
from learner.model import load_model
from learner.factory import make_solver


@pytest.fixture(scope="module")
def model():
    return load_model(default_model_dir("box2d-lite"))


def same_state(a, b):
    for x, y in ((a.pos, b.pos), (a.angle, b.angle), (a.vel, b.vel), (a.angvel, b.angvel)):
        assert np.array_equal(x, y)
    for x, y in zip(a.arbiters, b.arbiters):
        assert np.array_equal(x, y)


def pair(scene, make):
    one, separate = World(scene, solver=make()), World(scene, solver=make())
    separate.separate_calls = True
    return one, separate


KINDS = [("learned", {}), ("learned", {"members": 1}), ("hybrid", {}), ("hybrid", {"threshold": 1e9}),
         ("hybrid", {"velocity_cap": 0.0}), ("warm-start", {}), ("warm-start", {"iterations": 2})]


@pytest.mark.parametrize("name", ["bomb_stack", "bomb_pyramid", "bridge"])
@pytest.mark.parametrize("kind,options", KINDS, ids=[f"{k} {o}" for k, o in KINDS])
def test_one_call_learned_steps_equal_the_separate_calls(model, name, kind, options):
    scene = load_scene(name)
    one, separate = pair(scene, lambda: make_solver(kind, scene, model=model, **options))
    for _ in range(300 if name != "bridge" else 60):
        assert one.step() == separate.step()
        same_state(one, separate)
        if kind == "hybrid":
            assert np.array_equal(one.solver.last_decisions, separate.solver.last_decisions)


def test_without_accumulated_impulses_or_warm_starting(model):
    base = load_scene("bomb_stack")
    for scene in (dataclasses.replace(base, accumulate_impulses=False),
                  dataclasses.replace(base, warm_starting=False, position_correction=False)):
        for kind in ("learned", "hybrid", "warm-start"):
            one, separate = pair(scene, lambda: make_solver(kind, scene, model=model))
            for _ in range(80):
                assert one.step() == separate.step()
                same_state(one, separate)


def test_the_hybrid_buffers_the_same_deferred_cases(model, tmp_path):
    scene = load_scene("bomb_pyramid")
    buffers = [DeferralBuffer(tmp_path / f"{i}.sqlite3") for i in range(2)]
    one = World(scene, solver=make_solver("hybrid", scene, model=model, buffer=buffers[0]))
    separate = World(scene, solver=make_solver("hybrid", scene, model=model, buffer=buffers[1]))
    separate.separate_calls = True
    one.step(200)
    separate.step(200)
    one.solver.flush()
    separate.solver.flush()
    a, b = (buffer.load("box2d-lite", model.spec.key) for buffer in buffers)
    assert len(a["id"]) == len(b["id"]) > 0
    for key in ("features", "pk", "label", "reason"):
        assert np.array_equal(a[key], b[key])


@pytest.mark.parametrize("kind", ["learned", "hybrid", "warm-start"])
def test_the_one_call_step_skips_the_solve_seam(model, kind):
    scene = load_scene("bomb_stack")
    world = World(scene, solver=make_solver(kind, scene, model=model))
    calls = []
    solve = world.solver.solve
    world.solver.solve = lambda w: calls.append(w.arbiter_count) or solve(w)
    # 20 steps: the stack has settled into contact and the bomb has not scattered it yet (how
    # many contacts survive the impact depends on the model: the scene is chaotic).
    world.step(20)
    assert world.arbiter_count > 0 and not calls
    world.separate_calls = True
    world.step(5)
    assert len([c for c in calls if c]) == 5


def test_a_gravity_change_reaches_the_one_call_step(model):
    scene = load_scene("bomb_stack")
    one, separate = pair(scene, lambda: make_solver("hybrid", scene, model=model))
    for w in (one, separate):
        w.step(60)
        w.gravity[1] = -4.0  # in place: the cached kernel arguments must follow
    for _ in range(60):
        assert one.step() == separate.step()
        same_state(one, separate)


def _adaptive_scene(name, **options):
    return solver_scene(name, "box2d-lite", {"adaptive": True, **options})


def test_the_hybrid_honours_adaptive_iterations_in_both_paths(model):
    # The deferred arbiters' remaining passes freeze as the scene's adaptive solve would, the
    # one-call step equal to the separate calls; with a zero tolerance nothing freezes and the
    # hybrid is the plain scene's hybrid bit for bit.
    adaptive = _adaptive_scene("bomb_pyramid")
    one, separate = pair(adaptive, lambda: make_solver("hybrid", adaptive, model=model))
    frozen = 0
    for _ in range(200):
        stats = one.step()
        assert stats == separate.step()
        same_state(one, separate)
        frozen += stats["frozen"]
    assert frozen > 0
    plain_scene, never = load_scene("bomb_pyramid"), _adaptive_scene("bomb_pyramid", adaptive_tolerance_factor=0.0)
    plain, zero = World(plain_scene, solver=make_solver("hybrid", plain_scene, model=model)), \
        World(never, solver=make_solver("hybrid", never, model=model))
    for _ in range(200):
        assert zero.step()["frozen"] == 0
        plain.step()
        same_state(plain, zero)
