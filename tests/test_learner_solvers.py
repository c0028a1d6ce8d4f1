"""The learned and hybrid solvers: the contract's statistics, safety, and exactness when deferring."""
import json

import numpy as np
import pytest

from engine import World, load_scene
from cli.main import main as cli_main
from learner import gate
from learner.buffer import DeferralBuffer
from learner.solvers import make_solver
from learner_helpers import fresh_copy, tiny_model

STAT_KEYS = {"arbiters", "contacts", "learned", "deferred", "deferral_reasons"}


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
    assert buffer.summary()["by_reason"] == {"no_model": buffer.size()} and buffer.size() > 0
    assert buffer.summary()["by_scene"] == {"stack": buffer.size()}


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
    plain, hybrid, stats = run_both(scene, make_solver("hybrid", scene, model, buffer), 80)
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


def test_hybrid_accepts_only_what_the_gate_allows():
    model = tiny_model()
    scene = load_scene("bomb_box", {"x": 1.5})
    solver = make_solver("hybrid", scene, model)
    world = World(scene, solver=solver)
    learned = 0
    for _ in range(120):
        stats = world.step()
        assert stats["learned"] + stats["deferred"] == stats["arbiters"]
        assert np.count_nonzero(solver.last_decisions == gate.ACCEPTED) == stats["learned"]
        learned += stats["learned"]
    assert learned > 0 and solver.model_version == model.version


@pytest.mark.parametrize("kind", ["learned", "hybrid"])
def test_free_flight_and_joints_never_call_the_model(kind, monkeypatch):
    from learner import solvers

    model = fresh_copy(tiny_model())
    calls = []
    for name in ("learned_step", "hybrid_decide"):
        inner = getattr(solvers.fused, name)
        monkeypatch.setattr(solvers.fused, name, lambda *a, inner=inner, name=name: calls.append(name) or inner(*a))
    scene = load_scene("pendulum")  # a box on a joint, never touching the ground
    # The one-call step (its kernel skips the model without arbiters), then the separate calls
    # (where the spies see every model call).
    plain, other, stats = run_both(scene, make_solver(kind, scene, model), 100)
    assert all(s["arbiters"] == 0 and s["learned"] == 0 for s in stats)
    assert np.array_equal(plain.pos, other.pos) and np.array_equal(plain.angvel, other.angvel)
    separate = World(scene, solver=make_solver(kind, scene, model))
    separate.separate_calls = True
    separate.step(100)
    assert calls == [] and np.array_equal(plain.pos, separate.pos)
    # The same spies see the model called once a contact exists.
    scene = load_scene("bomb_box", {"x": 1.0})
    world = World(scene, solver=make_solver(kind, scene, model))
    world.separate_calls = True
    world.step(80)
    assert calls and set(calls) == {"learned_step" if kind == "learned" else "hybrid_decide"}


def test_replay_runs_the_hybrid_with_the_shipped_model(tmp_path, capsys):
    out = tmp_path / "run.json"
    assert cli_main(["replay", "bomb_box", "--steps", "40", "--solver", "hybrid", "--out", str(out)]) == 0
    frames = json.loads(out.read_text())["frames"]
    assert len(frames) == 40 and all("learned" in f and "deferred" in f for f in frames)
    assert sum(f["learned"] for f in frames) > 0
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
    plain, hybrid, stats = run_both(scene, make_solver("hybrid", scene, model), 400)
    assert np.array_equal(plain.pos, hybrid.pos)
    asleep = [s for s in stats if s.get("asleep")]
    assert asleep, "the stack should fall asleep within 400 steps"
    for s in stats:
        # When everything sleeps the world skips the solve (and its statistics) altogether.
        assert s.get("learned", 0) + s.get("deferred", 0) == s["arbiters"] - s.get("asleep", 0)


def test_the_step_path_never_imports_torch():
    import subprocess
    import sys

    code = ("import sys, learner, learner.solvers, learner.registry, learner.buffer, learner.evaluate; "
            "from engine import World, load_scene; s = load_scene('bomb_box'); "
            "from learner.registry import ModelRegistry; import tempfile, pathlib; "
            "r = ModelRegistry(pathlib.Path(tempfile.mkdtemp())); r.ensure_default(); "
            "World(s, solver=learner.solvers.make_solver('hybrid', s, r.load())).step(40); "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], cwd=str(__import__("pathlib").Path(__file__).parents[1])).returncode == 0


def test_batched_buffer_writes_keep_every_case_once_flushed(tmp_path):
    scene = load_scene("bomb_stack", {"x": 0.9})
    every, batched = DeferralBuffer(tmp_path / "a.sqlite"), DeferralBuffer(tmp_path / "b.sqlite")
    World(scene, solver=make_solver("hybrid", scene, None, every)).step(45)
    solver = make_solver("hybrid", scene, None, batched, flush_steps=20)
    World(scene, solver=solver).step(45)
    assert 0 < batched.size() < every.size()  # the last 5 steps' cases are still pending
    solver.flush()
    assert batched.size() == every.size()
