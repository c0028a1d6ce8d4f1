"""The learned and hybrid solvers: the contract's statistics, safety, and exactness when deferring."""
import copy
import json

import numpy as np
import pytest

from bench import teacher_forcing
from engine import World, load_scene
from cli.main import main as cli_main
from learner import gate
from learner.buffer import DeferralBuffer
from learner.factory import make_solver
from learner.model import EnsembleModel
from learner.sweeps import heldout_launches
from learner_helpers import fresh_copy, tiny_model

STAT_KEYS = {"arbiters", "contacts", "learned", "converged", "deferred", "deferral_reasons"}


def run_both(scene, solver, steps):
    plain, other = World(scene), World(scene, solver=solver)
    stats = [other.step() for _ in range(steps)]
    plain.step(steps)
    return plain, other, stats


def test_hybrid_without_a_model_is_the_analytic_solver_and_says_why(tmp_path):
    scene = load_scene("bomb_stack", {"x": 1.1})
    buffer = DeferralBuffer(tmp_path / "b.sqlite")
    plain, hybrid, stats = run_both(scene, make_solver("hybrid", scene, None, buffer, "stack"), 60)
    assert np.array_equal(plain.pos, hybrid.pos) and np.array_equal(plain.angvel, hybrid.angvel)
    last = stats[-1]
    assert set(last) == STAT_KEYS and set(last["deferral_reasons"]) == set(gate.ALL_REASONS)
    assert last["learned"] == 0 and last["deferred"] == last["arbiters"] == last["deferral_reasons"]["no_model"] > 0
    # Without a model there is no feature layout to learn in: nothing is buffered.
    hybrid.solver.flush()
    assert buffer.size() == 0


def test_a_model_of_another_method_is_never_used():
    model = fresh_copy(tiny_model())
    model.info["method"] = "soft-step"
    scene = load_scene("bomb_box", {"x": 2.0})
    solver = make_solver("hybrid", scene, model)
    model.forward = None  # would raise if called
    plain, hybrid, stats = run_both(scene, solver, 50)
    assert np.array_equal(plain.pos, hybrid.pos)
    assert sum(s["deferral_reasons"]["method_mismatch"] for s in stats) == sum(s["arbiters"] for s in stats) > 0


def test_deferring_everything_reproduces_the_analytic_step_and_labels_the_buffer(tmp_path):
    model = fresh_copy(tiny_model())
    model.info["gate"]["threshold"] = -1.0  # every prediction "uncertain"
    scene = load_scene("bomb_stack", {"x": -0.6})
    buffer = DeferralBuffer(tmp_path / "b.sqlite")
    # A zero certificate keeps no answer, not even the cheap passes' own.
    solver = make_solver("hybrid", scene, model, buffer, certificate=0.0, cases_per_second=100_000)
    plain, hybrid, stats = run_both(scene, solver, 80)
    solver.flush()
    assert np.array_equal(plain.pos, hybrid.pos) and np.array_equal(plain.vel, hybrid.vel)
    reasons = {k: sum(s["deferral_reasons"][k] for s in stats) for k in gate.ALL_REASONS}
    assert reasons["uncertain"] > 0 and sum(s["learned"] for s in stats) == 0
    assert sum(reasons.values()) == sum(s["arbiters"] for s in stats)
    cases = buffer.load("box2d-lite", model.spec.key)
    assert len(cases["id"]) > 0
    # Labels are the analytic impulses: all admissible, and the last ones are the world's.
    assert (cases["label"][:, [0, 2]] >= 0).all()
    arb = hybrid.arbiters
    last = np.stack((arb.pn[:, 0], arb.pt[:, 0], arb.pn[:, 1], arb.pt[:, 1]), 1)
    assert any(np.allclose(row, last[-1]) for row in cases["label"][-len(last):])


def test_learned_solver_applies_admissible_impulses_to_every_arbiter():
    model = tiny_model()
    scene = load_scene("bomb_stack", {"x": 0.4})
    world = World(scene, solver=make_solver("learned", scene, model))
    for _ in range(60):
        stats = world.step()
        arb = world.arbiters
        assert stats["learned"] == stats["arbiters"] and stats["deferred"] == 0
        assert (arb.pn >= 0).all()
        assert (np.abs(arb.pt) <= arb.friction[:, None] * arb.pn + 1e-12).all()
    assert world.is_finite()


def test_hybrid_counts_every_arbiter_once_and_keeps_only_certified_answers():
    model = tiny_model()
    scene = load_scene("bomb_stack", {"x": 1.5})
    solver = make_solver("hybrid", scene, model)
    world = World(scene, solver=solver)
    kept = 0
    for _ in range(120):
        stats = world.step()
        assert stats["learned"] + stats["converged"] + stats["deferred"] == stats["arbiters"]
        assert np.count_nonzero(solver.last_decisions == gate.ACCEPTED) == stats["learned"]
        assert np.count_nonzero(solver.last_decisions == gate.CONVERGED) == stats["converged"]
        kept += stats["learned"] + stats["converged"]
    assert kept > 0 and solver.model_version == model.version


def test_a_kept_answer_satisfies_its_contacts():
    """The certificate: one more solve of a kept arbiter, alone, moves its impulses by less than
    its tolerance. Judged on the state the step left, for the kept arbiters whose bodies no
    deferred arbiter touches (the remaining passes move only the deferred arbiters' bodies)."""
    from engine.solvers.certified import residuals
    from engine.solvers.certified import CERTIFICATE

    model = tiny_model()
    scene = load_scene("bomb_pyramid", {"x": 0.5})
    world = World(scene, solver=make_solver("hybrid", scene, model))
    world.separate_calls = True  # the solve seam: the state after the solve, before integrate
    checked = 0
    for _ in range(90):
        world.collide()
        world.prestep()
        world.solver.solve(world)
        arb = world.arbiters
        kept = teacher_forcing.kept(world.solver.last_decisions)
        m_eff = 1.0 / (world.inv_mass[arb.body1] + world.inv_mass[arb.body2])
        limit = CERTIFICATE * 0.01 * m_eff * np.hypot(*world.gravity) * world.dt
        moved = np.zeros(world.n_bodies, dtype=bool)
        moved[arb.body1[~kept]] = moved[arb.body2[~kept]] = True
        moved &= world.inv_mass > 0
        alone = kept & ~moved[arb.body1] & ~moved[arb.body2]
        change = residuals(arb, alone, world.bodies)
        assert (change[alone] < limit[alone]).all()
        checked += int(alone.sum())
        from engine.integrate import integrate_velocities
        integrate_velocities(world.bodies, world.dt)
        world.step_count += 1
    assert checked > 0


@pytest.mark.parametrize("kind", ["learned", "hybrid"])
def test_free_flight_and_joints_are_the_analytic_step(kind):
    model = fresh_copy(tiny_model())
    scene = load_scene("pendulum")  # a box on a joint, never touching the ground
    plain, other, stats = run_both(scene, make_solver(kind, scene, model), 100)
    assert all(s["arbiters"] == 0 and s["learned"] == 0 for s in stats)
    assert np.array_equal(plain.pos, other.pos) and np.array_equal(plain.angvel, other.angvel)
    separate = World(scene, solver=make_solver(kind, scene, model))
    separate.separate_calls = True
    separate.step(100)
    assert np.array_equal(plain.pos, separate.pos)


def test_replay_runs_the_hybrid_with_the_shipped_model(tmp_path, capsys):
    out = tmp_path / "run.json"
    assert cli_main(["replay", "bomb_box", "--steps", "40", "--solver", "hybrid", "--out", str(out)]) == 0
    frames = json.loads(out.read_text())["frames"]
    assert len(frames) == 40 and all("learned" in f and "deferred" in f for f in frames)
    assert sum(f["learned"] + f["converged"] for f in frames) > 0
    assert cli_main(["replay", "bomb_box", "--steps", "10", "--solver", "learned"]) == 0


def test_unknown_solver_kind_is_refused():
    with pytest.raises(ValueError):
        make_solver("magic", load_scene("single_box"))
    assert make_solver("analytic", load_scene("single_box")) is None


def test_sleeping_arbiters_are_neither_modelled_nor_solved():
    from engine.catalog import scene_dict
    from engine.scene import scene_from_dict

    data = scene_dict("vertical_stack")
    data["solver"] = {"method": "box2d-lite", "sleep": True}
    scene = scene_from_dict(data)
    model = fresh_copy(tiny_model())
    model.info["gate"]["threshold"] = -1.0  # defer everything: must equal the analytic step
    plain, hybrid, stats = run_both(scene, make_solver("hybrid", scene, model, certificate=0.0), 400)
    assert np.array_equal(plain.pos, hybrid.pos)
    asleep = [s for s in stats if s.get("asleep")]
    assert asleep, "the stack should fall asleep within 400 steps"
    for s in stats:
        # When everything sleeps the world skips the solve (and its statistics) altogether.
        assert s.get("learned", 0) + s.get("converged", 0) + s.get("deferred", 0) == s["arbiters"] - s.get("asleep", 0)


def test_the_step_path_never_imports_torch():
    import subprocess
    import sys

    code = ("import sys, learner, learner.factory, learner.registry, learner.buffer, bench.evaluate; "
            "from engine import World, load_scene; s = load_scene('bomb_box'); "
            "from learner.registry import ModelRegistry; import tempfile, pathlib; "
            "r = ModelRegistry(pathlib.Path(tempfile.mkdtemp())); r.ensure_default(); "
            "World(s, solver=learner.factory.make_solver('hybrid', s, r.load())).step(40); "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], cwd=str(__import__("pathlib").Path(__file__).parents[1])).returncode == 0


def test_buffer_writes_wait_for_the_simulated_second_or_a_flush(tmp_path):
    model = fresh_copy(tiny_model())
    model.info["gate"]["threshold"] = -1.0
    scene = load_scene("bomb_stack", {"x": 0.9})
    buffer = DeferralBuffer(tmp_path / "b.sqlite")
    solver = make_solver("hybrid", scene, model, buffer, certificate=0.0)
    world = World(scene, solver=solver)
    world.step(30)  # half a simulated second: the cases wait in the world's pool
    assert buffer.size() == 0 and solver.pending_cases() > 0
    assert solver.flush() == buffer.size() > 0 and solver.pending_cases() == 0
    world.step(90)
    solver.flush()
    # At most the budget per simulated second (two seconds have begun).
    assert buffer.size() <= 2 * solver.budget.per_second


def test_an_island_that_keeps_failing_skips_the_network_and_retries():
    from learner.solvers import RETRY_EVERY, SKIP_AFTER

    model = fresh_copy(tiny_model())
    scene = load_scene("vertical_stack")
    # A zero certificate keeps nothing, so every network answer fails it.
    world = World(scene, solver=make_solver("hybrid", scene, model, certificate=0.0))
    world.step(60)  # the stack has landed: one island, the same arbiters from step to step
    reasons = [world.step()["deferral_reasons"] for _ in range(2 * RETRY_EVERY)]
    skipped = [r["skipped"] > 0 for r in reasons]
    asked = [r["uncertified"] + r["uncertain"] + r["inadmissible"] + r["out_of_domain"] > 0 for r in reasons]
    assert sum(skipped) >= 2 * RETRY_EVERY - 2 * (SKIP_AFTER + 2)
    assert any(asked) and all(a or s for a, s in zip(asked, skipped))


def test_an_island_that_barely_changes_keeps_its_streak_and_one_that_grows_starts_over():
    """The skip state of one island (root body 0) across steps: a failing island that gains one
    arbiter of 16 still skips the network; one that gains a third of its arbiters is asked again."""
    from learner.learned_step import skipping, update_streaks

    streak, island_size = np.zeros(4, np.int64), np.zeros(4, np.int64)
    for n in [16] * 9 + [17]:
        root, size = np.zeros(n, np.int64), np.array([n, 0, 0, 0])
        asked = ~skipping(root, size, streak, island_size, 8, 30)
        update_streaks(root, size, streak, island_size, np.ones(n, np.bool_), np.zeros(n, np.bool_))
    assert not asked.any() and streak[0] == 9
    root, size = np.zeros(22, np.int64), np.array([22, 0, 0, 0])
    assert not skipping(root, size, streak, island_size, 8, 30).any()
    update_streaks(root, size, streak, island_size, np.ones(22, np.bool_), np.zeros(22, np.bool_))
    assert streak[0] == 0


def test_offer_block_carries_the_offered_rows_of_every_field():
    """A step's buffer cases cross from the kernel as one block: each field's offered rows come
    back with the whole-step arrays' values and dtypes, best first."""
    from engine.arbiters import from_flat
    from learner.case_budget import FIELDS
    from learner.learned_step import offer_block, offer_fields

    world = World(load_scene("pyramid_11"))
    world.step(30)
    arb = from_flat(world.flat_arbiters())
    n = arb.body1.shape[0]
    assert n > 3
    rng = np.random.default_rng(3)
    features, scale, m_eff = rng.normal(size=(n, 7)), rng.random(n), rng.random(n)
    pk, label, codes = rng.normal(size=(n, 4)), rng.normal(size=(n, 4)), rng.integers(0, gate.N_CODES, n)
    priority = rng.random(n)
    rows = np.array([n - 1, 0, n // 2])
    arrays, got_priority = offer_fields(offer_block(arb, rows, features, scale, m_eff, pk, label, codes, priority))
    whole = dict(zip(FIELDS, (features, pk, label, scale, m_eff, arb.count, arb.friction, codes)))
    for name, got in zip(FIELDS, arrays):
        assert got.dtype == np.asarray(whole[name]).dtype, name
        assert np.array_equal(got, np.asarray(whole[name])[rows]), name
    assert np.array_equal(got_priority, priority[rows])
    empty, _ = offer_fields(offer_block(arb, rows[:0], features, scale, m_eff, pk, label, codes, priority))
    assert all(a.shape[0] == 0 for a in empty)


def test_with_no_pass_before_the_network_no_warm_start_is_kept_unsolved():
    # At K = 0 a kept warm start is last step's impulses applied again, and nothing removes the
    # velocity they leave: a box resting on the ground gained that much every step and tipped.
    info = copy.deepcopy(tiny_model().info)
    info["features"]["k_iterations"] = 0
    model = EnsembleModel(tiny_model().weights, tiny_model().biases, info)
    scene = heldout_launches("scenario1", 4)[1].build()  # the box rests; the bomb arrives at step 33
    # No network answer is kept (an uncertainty threshold of 0): only a kept warm start could
    # leave the analytic trajectory.
    plain, hybrid, stats = run_both(scene, make_solver("hybrid", scene, model, threshold=0.0), 30)
    assert np.abs(hybrid.vel - plain.vel).max() < 1e-12 and np.abs(hybrid.pos - plain.pos).max() < 1e-12
    assert all(s["converged"] == 0 for s in stats) and sum(s["arbiters"] for s in stats) > 0
