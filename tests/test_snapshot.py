"""Snapshots continue bit for bit: on every catalog scene, with both methods, the analytic and the
hybrid solver, taken mid-impact and at rest, through the JSON and the binary document and a
shard's kept record (engine/block_snapshot.py); equal state hashes at every step, and equal
carried arrays (every carrier: engine/carried.py)."""
import json

import msgpack
import numpy as np
import pytest

from engine import World, block_snapshot
from engine.actions import Actions, drive
from engine.carried import capture
from engine.catalog import CATALOG, solver_scene
from engine.snapshot import decode, encode, restore, state_hash, take, world_from
from learner.defaults import default_model_dir
from learner.factory import make_solver
from learner.model import load_model

METHODS = ("box2d-lite", "soft-step")
SOLVERS = ("analytic", "hybrid")
# After each snapshot, the copy and the original step this many steps side by side.
FOLLOW = 20
# "rest": the first step from REST_FROM on where no dynamic body moves faster than REST_SPEED
# ("late", at LAST, for a scene still moving then); "impact": the first step from 3 on where the
# arbiters changed while a body moved faster than IMPACT_SPEED ("early", at EARLY, for a scene
# with no such step by then: a resting one, or joints without contacts).
REST_FROM, REST_SPEED, LAST = 90, 0.05, 240
IMPACT_SPEED, EARLY = 0.5, 30
LIMITS = {"max_bodies": 20_000, "max_arbiters": 10 ** 6}


# The shipped model: a soft-step world's hybrid defers every arbiter to soft-step's own solve
# (method_mismatch), as the service's does.
MODEL = load_model(default_model_dir("box2d-lite"))


def solver_for(kind, scene):
    return make_solver(kind, scene, model=MODEL) if kind != "analytic" else None


def same_state(a, b):
    """Every carried array bit for bit, and the state hashes."""
    ca, cb = capture(a), capture(b)
    assert ca.keys() == cb.keys()
    for name in ca:
        assert ca[name].dtype == cb[name].dtype and ca[name].shape == cb[name].shape, name
        assert ca[name].tobytes() == cb[name].tobytes(), f"{name} differs at step {a.step_count}"
    assert state_hash(a) == state_hash(b)
    assert a.step_count == b.step_count


def copy_through_documents(snap, kind, binary):
    """A new world from the snapshot's document, as a client would get it back."""
    if binary:
        doc = msgpack.unpackb(msgpack.packb(encode(snap, binary=True)))
    else:
        doc = json.loads(json.dumps(encode(snap)))
    restored = decode(doc, **LIMITS)
    return world_from(restored, solver=solver_for(kind, restored.scene))


def copy_through_record(world, kind):
    """A new world from the world's kept record, as another shard would make it."""
    restored = block_snapshot.read(block_snapshot.write(world, {"solver": kind}), **LIMITS)
    return world_from(restored, solver=solver_for(kind, restored.scene))


def speeds(world):
    dynamic = world.inv_mass != 0.0
    return float(np.max(np.hypot(world.vel[dynamic, 0], world.vel[dynamic, 1]), initial=0.0))


def moments(world):
    """Step the world to its two moments, yielding the name of each there."""
    first = last = False
    arbiters = world.arbiter_count
    while not last:
        world.step()
        changed, arbiters = world.arbiter_count != arbiters, world.arbiter_count
        if not first and world.step_count >= 3 and changed and speeds(world) > IMPACT_SPEED:
            first = True
            yield "impact"
        elif not first and world.step_count == EARLY:
            first = True
            yield "early"
        elif first and world.step_count >= REST_FROM and speeds(world) < REST_SPEED:
            last = True
            yield "rest"
        elif first and world.step_count >= LAST:
            last = True
            yield "late"


def follow(original, *copies, steps=FOLLOW):
    """The original and its copies step side by side; the original is left where it got to."""
    for copy in copies:
        same_state(original, copy)
    for _ in range(steps):
        original.step()
        for copy in copies:
            copy.step()
            same_state(original, copy)


@pytest.mark.parametrize("kind", SOLVERS)
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", list(CATALOG))
def test_a_restored_world_continues_bit_for_bit(name, method, kind):
    scene = solver_scene(name, method)
    world = World(scene, solver=solver_for(kind, scene))
    seen = []
    for moment in moments(world):
        snap = take(world, {"solver": kind})
        # The binary form at the first moment, JSON at the second: both are the same document.
        copy = copy_through_documents(snap, kind, binary=not seen)
        copies = (copy, copy_through_record(world, kind)) if not seen else (copy,)
        if moment == "impact":
            assert world.arbiter_count > 0  # in contact, moving: the impulses matter
        seen.append(moment)
        follow(world, *copies)
    assert len(seen) == 2


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", ["vertical_stack", "pyramid_8", "bomb_stack", "single_box"])
def test_sleeping_islands_are_carried(name, method):
    scene = solver_scene(name, method, {"sleep": True})
    world = World(scene)
    world.step(200)
    asleep = int(np.count_nonzero(world.sleep.island != -1))
    copy = world_from(decode(json.loads(json.dumps(encode(take(world)))), **LIMITS))
    kept = copy_through_record(world, "analytic")
    follow(world, copy, kept, steps=10)
    # A push on the top body wakes its island in both, the same way.
    top = int(np.argmax(np.where(world.inv_mass != 0.0, world.pos[:, 1], -np.inf)))
    push = [{"body": top, "impulse": [5.0, 0.0], "point": [float(world.pos[top, 0]), float(world.pos[top, 1]) + 0.3]}]
    drive(world, Actions.parse(world, push), 1)
    drive(copy, Actions.parse(copy, push), 1)
    drive(kept, Actions.parse(kept, push), 1)
    follow(world, copy, kept, steps=10)
    assert asleep > 0, "nothing slept: the sleep state was not exercised"


@pytest.mark.parametrize("kind", SOLVERS)
@pytest.mark.parametrize("name", ["pyramid_11", "bomb_stack"])
def test_a_certified_world_continues_bit_for_bit(name, kind):
    # box2d-lite's certified solve (passes until every contact is certified) carries nothing of its own.
    scene = solver_scene(name, "box2d-lite", {"certify": True})
    world = World(scene, solver=solver_for(kind, scene))
    for _ in moments(world):
        follow(world, copy_through_documents(take(world), kind, binary=False))


def test_restoring_in_place_rewinds_a_world():
    scene = solver_scene("bomb_pyramid", "box2d-lite")
    world = World(scene, solver=solver_for("hybrid", scene))
    world.step(60)
    snap = take(world)
    twin = world_from(snap, solver=solver_for("hybrid", scene))
    world.step(40)  # on, then back
    restore(world, snap)
    follow(world, twin)


def test_the_pair_cache_is_not_needed_to_continue():
    # The one-call box2d-lite step keeps candidate pairs between steps; a restored world starts
    # without them (it sweeps first) and still makes the same arbiters, in the same order.
    scene = solver_scene("pyramid_20", "box2d-lite")
    world = World(scene)
    world.step(120)
    copy = world_from(take(world))
    assert world.method.pair_cache()[1] == 1 and copy.method.pair_cache()[1] == 0  # CACHE_VALID: warm, cold
    follow(world, copy, steps=40)


def test_the_hash_tells_states_apart():
    scene = solver_scene("bomb_box", "box2d-lite")
    world = World(scene)
    hashes = set()
    for _ in range(30):
        world.step()
        hashes.add(state_hash(world))
    assert len(hashes) == 30
    other = World(scene, solver=solver_for("hybrid", scene))
    other.step(30)
    assert state_hash(other) != state_hash(world)  # the solver is part of what the next step depends on


@pytest.mark.parametrize("name, method, kind, dropped", [
    ("bomb_stack", "box2d-lite", "analytic", "arbiters.pt"),
    ("pendulum", "box2d-lite", "analytic", "joints.p"),
    ("tall_stack", "soft-step", "analytic", "method.need"),
    ("pyramid", "box2d-lite", "hybrid", "solver.island_streak"),
])
def test_a_snapshot_without_a_carrier_does_not_continue(name, method, kind, dropped):
    # The other side of the continuation tests: each carrier decides some catalog scene's future,
    # so a snapshot that left it out would be caught (the moment it matters: the scene's last).
    scene = solver_scene(name, method)
    world = World(scene, solver=solver_for(kind, scene))
    for _ in moments(world):
        pass
    snap = take(world)
    snap.arrays[dropped] = np.zeros_like(snap.arrays[dropped])
    if dropped == "solver.island_streak":
        snap.arrays["solver.island_size"] = np.zeros_like(snap.arrays["solver.island_size"])
    copy = world_from(snap, solver=solver_for(kind, scene))
    for _ in range(FOLLOW):
        world.step()
        copy.step()
    assert copy.pos.tobytes() != world.pos.tobytes() or copy.vel.tobytes() != world.vel.tobytes()
