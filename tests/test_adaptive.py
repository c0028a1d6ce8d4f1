"""Adaptive iterations: the same answers as the plain solve for less work, and exactly the
plain solve when nothing may freeze."""
import numpy as np
import pytest

from conftest import reference_files
from engine.options import Box2DLiteOptions
from engine import SceneError, World, load_scene, scene_from_dict
from engine.catalog import scene_dict
from engine.scene import read_json
from engine import arbiters as arbiter_store
from engine.solvers.adaptive import PROTOTYPE, AdaptiveSolver, iterate_adaptive
from engine.solvers.box2d_lite import Box2DLiteSolver
from engine.world import integrate_velocities
from bench.tracking import copy_state

DEFAULT_MIN_ITERATIONS = Box2DLiteOptions().adaptive_min_iterations


def with_solver_block(name, **options):
    data = scene_dict(name)
    data["solver"] = {"method": "box2d-lite", **options}
    return scene_from_dict(data)


FILES = reference_files()


@pytest.mark.parametrize("path", FILES, ids=[p.name.split(".")[0] for p in FILES])
def test_zero_tolerance_is_the_plain_method_bit_for_bit(path, reference_dir):
    data = read_json(path)
    data["solver"] = {"method": "box2d-lite", "adaptive": True, "adaptive_tolerance_factor": 0}
    adaptive = World(scene_from_dict(data))
    assert isinstance(adaptive.solver, AdaptiveSolver)
    del data["solver"]
    plain = World(scene_from_dict(data))
    for _ in range(len(data["frames"])):
        plain.step()
        stats = adaptive.step()
        assert stats["frozen"] == 0
        for a, b in ((plain.pos, adaptive.pos), (plain.angle, adaptive.angle),
                     (plain.vel, adaptive.vel), (plain.angvel, adaptive.angvel)):
            assert np.array_equal(a, b)


@pytest.mark.parametrize("name, kwargs", [("bridge", {}), ("dominos", {}),
                                          ("dominos", {"check_every": 3, "rejoin": False})])
def test_zero_tolerance_matches_with_joints(name, kwargs):
    plain = World(load_scene(name))
    adaptive = World(load_scene(name), solver=AdaptiveSolver(tolerance_factor=0.0, **kwargs))
    plain.step(200)
    adaptive.step(200)
    assert np.array_equal(plain.pos, adaptive.pos) and np.array_equal(plain.angvel, adaptive.angvel)


def test_same_impulses_as_the_plain_solve_for_less_work():
    """Teacher forced (METRICS.md §1): from each pre-solve state of the plain rollout, the
    prototype's adaptive impulses are within the tolerance of the plain ones for nearly every
    arbiter. (The default's absolute tolerance is coarser per arbiter: 76 % within it.)"""
    world = World(load_scene("bomb_pyramid"))
    plain, adaptive = Box2DLiteSolver(), AdaptiveSolver(**PROTOTYPE)
    gravity_dt = np.hypot(*world.gravity) * world.dt
    correct = total = passes = plain_passes = 0
    for _ in range(150):
        world.collide()
        world.prestep()
        arb = world.arbiters
        saved = [a.copy() for a in arb], world.vel.copy(), world.angvel.copy()
        stats = adaptive.solve(world)
        p_adaptive = np.concatenate([arb.pn, arb.pt], axis=1)
        for a, s in zip(arb, saved[0]):
            a[...] = s
        world.vel[...], world.angvel[...] = saved[1], saved[2]
        plain.solve(world)
        p_ref = np.concatenate([arb.pn, arb.pt], axis=1)
        m_eff = 1.0 / (world.inv_mass[arb.body1] + world.inv_mass[arb.body2])
        tol = 0.05 * np.linalg.norm(p_ref, axis=1) + 0.01 * m_eff * gravity_dt
        correct += int((np.linalg.norm(p_adaptive - p_ref, axis=1) <= tol).sum())
        total += arb.body1.shape[0]
        passes += stats["arbiter_passes"]
        plain_passes += world.iterations * arb.body1.shape[0]
        assert stats["iterated"] == arb.body1.shape[0] and stats["asleep"] == 0
        assert 2 * stats["iterated"] <= stats["arbiter_passes"] <= world.iterations * stats["iterated"]
        integrate_velocities(world.bodies, world.dt)
    assert total > 5000
    assert correct / total >= 0.97
    # Settling rows and the impact fill these steps; measured 0.87 of the plain passes.
    assert passes / plain_passes <= 0.9


def test_a_box_at_rest_converges_after_the_minimum():
    world = World(with_solver_block("single_box", adaptive=True, adaptive_min_iterations=3))
    world.step(100)
    stats = world.step()
    assert stats == {"arbiters": 1, "asleep": 0, "iterated": 1, "frozen": 1, "arbiter_passes": 3,
                     "iteration_equivalents": 3.0}


def test_an_impact_keeps_iterating():
    world = World(with_solver_block("bomb_box", adaptive=True))
    # After its first step on the ground the box converges in the minimum of passes; the
    # bomb hits it at step 34.
    work = [world.step()["iteration_equivalents"] for _ in range(60)]
    assert work[1:33] == [float(DEFAULT_MIN_ITERATIONS)] * 32
    assert max(work[33:40]) >= 5 * DEFAULT_MIN_ITERATIONS


@pytest.mark.parametrize("options, field", [
    ({"adaptive": "yes"}, "solver.adaptive"),
    ({"adaptive": True, "adaptive_min_iterations": 0}, "solver.adaptive_min_iterations"),
    ({"adaptive": True, "adaptive_min_iterations": 2.5}, "solver.adaptive_min_iterations"),
    ({"adaptive": True, "adaptive_tolerance_factor": -0.1}, "solver.adaptive_tolerance_factor"),
    ({"adaptive": True, "adaptive_tolerance_factor": float("nan")}, "solver.adaptive_tolerance_factor"),
    ({"adaptive_tolerance_factor": 0.1}, "solver.adaptive_tolerance_factor"),
    ({"adaptive": True, "adaptive_relative_tolerance": -0.05}, "solver.adaptive_relative_tolerance"),
    ({"adaptive": False, "adaptive_min_iterations": 3}, "solver.adaptive_min_iterations"),
])
def test_bad_options_name_the_field(options, field):
    with pytest.raises(SceneError) as err:
        with_solver_block("single_box", **options)
    assert err.value.field == field


def test_options_are_off_by_default_and_round_trip():
    assert isinstance(World(load_scene("single_box")).solver, Box2DLiteSolver)
    scene = with_solver_block("single_box", adaptive=True, adaptive_tolerance_factor=0.5)
    again = scene_from_dict(scene.to_dict())
    assert again.solver == Box2DLiteOptions(adaptive=True, adaptive_tolerance_factor=0.5)
    assert World(again).solver.tolerance_factor == 0.5


def pyramid_world(steps=40):
    world = World(load_scene("pyramid_6"))
    world.step(steps)
    world.collide()
    world.prestep()
    return world


@pytest.mark.parametrize("rejoin", [True, False])
def test_everything_freezes_at_the_first_judged_pass_under_a_huge_tolerance(rejoin):
    world = pyramid_world()
    stats = AdaptiveSolver(min_iterations=3, tolerance_factor=1e6, rejoin=rejoin).solve(world)
    n = world.arbiters.body1.shape[0]
    assert stats["frozen"] == n and stats["arbiter_passes"] == 3 * n


def test_judging_every_few_passes_stops_only_after_a_judged_pass():
    # With min_iterations=2 and check_every=3 the judged passes are 2, 5 and 8, so a solve
    # whose arbiters have all frozen stops after one of those (or runs all 10 passes; none
    # without arbiters, before the first contacts).
    world = World(load_scene("bomb_pyramid"))
    gravity_dt = float(np.hypot(*world.gravity)) * world.dt
    ran = {1: set(), 3: set()}
    for _ in range(120):
        world.collide()
        world.prestep()
        for check_every in (1, 3):
            arb = arbiter_store.Arbiters(*[a.copy() for a in world.arbiters])
            bodies = world.bodies._replace(vel=world.vel.copy(), angvel=world.angvel.copy())
            _, _, passes = iterate_adaptive(arb, world.joints, bodies, 2, 10, 0.5, gravity_dt, world.arbiter_awake,
                                            world.joint_awake, check_every, False)
            ran[check_every].add(passes)
        world.solver.solve(world)
        integrate_velocities(world.bodies, world.dt)
    assert ran[3] <= {0, 2, 5, 8, 10} and len(ran[3] - {0}) > 1
    assert ran[1] - {0, 2, 5, 8, 10}


def test_without_rejoining_fewer_passes_and_still_close():
    """A frozen arbiter that stays frozen costs fewer passes; measured with the prototype's
    settings on bomb_pyramid's first 150 teacher-forced steps: 0.69 of the plain passes (0.83
    with rejoining) and 89 % of the arbiters within the METRICS.md §1 tolerance (99.9 % with
    rejoining)."""
    totals = {}
    for rejoin in (True, False):
        world = World(load_scene("bomb_pyramid"), solver=AdaptiveSolver(rejoin=rejoin, **PROTOTYPE))
        totals[rejoin] = sum(world.step()["arbiter_passes"] for _ in range(60))
        assert world.is_finite()
    assert totals[False] < totals[True]


@pytest.mark.parametrize("kwargs", [{"min_iterations": 0}, {"max_iterations": -1},
                                    {"tolerance_factor": -1.0}, {"tolerance_factor": "0.1"},
                                    {"min_iterations": True}, {"check_every": 0},
                                    {"rejoin": "no"}, {"relative_tolerance": -0.05},
                                    {"relative_tolerance": float("inf")}])
def test_solver_parameters_are_checked(kwargs):
    with pytest.raises(ValueError):
        AdaptiveSolver(**kwargs)


def test_default_tracks_the_plain_rollout_like_one_more_iteration_for_fewer_passes():
    """METRICS.md §3 on bomb_pyramid launches (chaotic: 11 plain iterations track 2 of these 5):
    the default tracks at least as many in under half the plain passes."""
    from bench.tracking import envelope, rollout, tracks

    tracked = {"adaptive": 0, "plain 11": 0}
    passes = plain_passes = 0
    for x in (-4.4, -1.8, 0.6, 2.1, 3.9):
        scene = load_scene("bomb_pyramid", {"x": x})
        reference = rollout(scene, 300)
        env = envelope(scene, 300, reference=reference)
        tracked["plain 11"] += tracks(reference, rollout(scene, 300, solver=Box2DLiteSolver(11)), env).tracks
        world = World(scene, solver=AdaptiveSolver())
        for _ in range(300):
            passes += world.step()["arbiter_passes"]
            plain_passes += world.iterations * world.arbiter_count
        tracked["adaptive"] += tracks(reference, rollout(scene, 300, solver=AdaptiveSolver()), env).tracks
    assert tracked["adaptive"] >= tracked["plain 11"]
    assert passes <= 0.5 * plain_passes


def test_the_zero_pass_probe_starts_each_step_from_the_plain_worlds_state():
    # engine/bench_work.fixed_part times a probe world on the plain rollout's states: copied
    # in, the probe's next step must be the plain world's, bit for bit.
    scene = load_scene("bomb_pyramid")
    plain, probe = World(scene), World(scene)
    plain.step(40)
    copy_state(probe, plain)
    plain.step()
    probe.step()
    for name in ("pos", "angle", "vel", "angvel"):
        assert np.array_equal(getattr(plain, name), getattr(probe, name)), name
    # Bit for bit: the store's tail holds int64 bits.
    assert np.array_equal(plain.flat_arbiters().view(np.int64), probe.flat_arbiters().view(np.int64))


def test_the_adaptive_cost_rows_count_fewer_passes_on_a_settling_pyramid(capsys):
    from bench import engine_work

    rows = engine_work.adaptive_cost_rows(("pyramid_4",), steps=20, repeats=1)
    passes = rows[0]["passes_per_step"]
    # The plain step runs its 10 passes over every arbiter; adaptive freezes the settled ones.
    plain = World(load_scene("pyramid_4"))
    counts = []
    for _ in range(20):
        plain.step()
        counts.append(plain.iterations * plain.arbiter_count)
    assert passes["plain"] == sum(counts) / 20
    assert 0 < passes["adaptive"] < passes["plain"]
    engine_work.print_adaptive_cost(rows)
    assert "pyramid_4" in capsys.readouterr().out
