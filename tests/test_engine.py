"""Physics checks that need no recording: momentum, rest, joints, reset, the solver seam."""
import numpy as np
import pytest

from engine import World, load_scene
from engine.broadphase import overlapping_pairs, rotations
from engine.catalog import describe
from engine.scene import scene_from_dict


def two_boxes(velocity=(-3.0, 0.0), spin=0.0, gravity=(0.0, 0.0)):
    return scene_from_dict({
        "gravity": list(gravity),
        "bodies": [
            {"size": [1, 1], "mass": 2.0, "position": [0, 0]},
            {"size": [1, 1], "mass": 5.0, "position": [1.05, 0.2], "rotation": 0.3,
             "velocity": list(velocity), "angular_velocity": spin},
        ],
    })


def momentum(world):
    m = 1.0 / world.inv_mass
    return (m[:, None] * world.vel).sum(axis=0)


def test_collision_exchanges_momentum_equally():
    world = World(two_boxes(spin=2.0))
    before = momentum(world)
    touched = False
    for _ in range(60):
        world.step()
        touched |= world.contact_count > 0
    assert touched, "the boxes never collided"
    after = momentum(world)
    np.testing.assert_allclose(after, before, rtol=0, atol=1e-9)
    # Both bodies' velocities actually changed: momentum moved from one to the other.
    assert abs(world.vel[0, 0]) > 0.1


def test_resting_box_stays_at_rest():
    world = World(load_scene("single_box"))
    world.step(240)  # drop from 4 m and settle
    settled = world.pos[1].copy()
    world.step(300)
    assert np.abs(world.pos[1] - settled).max() < 1e-3
    assert np.abs(world.vel[1]).max() < 1e-2 and abs(world.angvel[1]) < 1e-2
    # Resting on the ground's top face (y = 0) within the allowed penetration.
    assert 0.5 - 0.011 < world.pos[1, 1] < 0.5 + 1e-6


def anchor_gap(world, j):
    jt = world.joints
    b1, b2 = jt.body1[j], jt.body2[j]
    p = []
    for body, local in ((b1, jt.local1[j]), (b2, jt.local2[j])):
        c, s = np.cos(world.angle[body]), np.sin(world.angle[body])
        p.append(world.pos[body] + [c * local[0] - s * local[1], s * local[0] + c * local[1]])
    return float(np.linalg.norm(p[1] - p[0]))


@pytest.mark.parametrize("name", ["pendulum", "multi_pendulum", "bridge"])
def test_joints_hold_their_anchors(name):
    world = World(load_scene(name))
    worst = 0.0
    for _ in range(300):
        world.step()
        worst = max(worst, max(anchor_gap(world, j) for j in range(len(world.joints.body1))))
    limit = 0.02 if name == "pendulum" else 0.25  # soft joints stretch under load by design
    assert world.is_finite()
    assert worst < limit, f"joint anchors drifted {worst:.3f} m apart"


def test_pendulum_swings_through():
    world = World(load_scene("pendulum"))
    xs = []
    for _ in range(200):
        world.step()
        xs.append(world.pos[1, 0])
    assert min(xs) < -8.0, "a rigid pendulum from 9 m right should swing to the far side"


def test_reset_repeats_bit_for_bit():
    world = World(load_scene("bomb_stack", {"x": 1.5}))
    world.step(120)
    first = world.state()
    world.reset()
    assert world.step_count == 0
    world.step(120)
    assert world.state() == first


def test_state_is_plain_lists_shaped_like_a_frame():
    world = World(load_scene("pyramid_11"))
    world.step(3)
    state = world.state()
    assert set(state) == {"position", "rotation", "velocity", "angular_velocity"}
    assert len(state["position"]) == 67 and len(state["position"][0]) == 2
    assert all(isinstance(v, float) for v in state["rotation"])


def all_pairs(n, inv_mass):
    """Every pair Box2D-Lite would test, in its order; the reference the fast path is checked against."""
    i, j = np.triu_indices(n, k=1)
    keep = ~((inv_mass[i] == 0.0) & (inv_mass[j] == 0.0))
    return np.stack([i[keep], j[keep]], axis=1).astype(np.int64)


@pytest.mark.parametrize("name,steps", [("pyramid_11", 200), ("dominos", 200), ("bomb_stack", 120),
                                        ("tall_stack_30", 120),
                                        ("varying_friction", 200), ("teeter", 200)])
def test_broad_phase_finds_exactly_the_all_pairs_contacts(name, steps):
    """The sweep must give the same arbiters as Box2D-Lite's test of every pair."""
    world = World(load_scene(name))
    no_margin = np.zeros(world.n_bodies)
    seen = 0
    for _ in range(steps):
        world.step()
        if world.step_count % 20:
            continue
        from engine.arbiters import update_arbiters

        def touching(pairs):
            _, arb = update_arbiters(pairs, world.pos, *rotations(world.angle), world.half, world.friction,
                                     no_margin, world.flat_arbiters(), True)
            return list(zip(arb.body1.tolist(), arb.body2.tolist()))

        fast = touching(overlapping_pairs(world.pos, *rotations(world.angle), world.half, world.inv_mass, no_margin))
        every = touching(all_pairs(world.n_bodies, world.inv_mass))
        assert fast == every, f"step {world.step_count}: broad phase differs from all pairs"
        seen += len(every)
    assert seen > 0


class CountingSolver:
    """A stand-in contact solve: no impulses at all, so boxes fall through each other."""

    name = "none"

    def __init__(self):
        self.calls = 0

    def solve(self, world):
        self.calls += 1
        return {"arbiters": len(world.arbiters.body1)}


def test_solver_seam_replaces_the_contact_solve():
    solver = CountingSolver()
    world = World(load_scene("single_box"), solver=solver)
    stats = world.step(100)
    assert solver.calls == 100 and set(stats) == {"arbiters"}
    # With no contact solve nothing holds the box up: it sinks into the ground.
    assert world.pos[1, 1] < 0.0


@pytest.mark.parametrize("name", [n for n, _ in describe()])
def test_every_catalog_scene_steps_and_stays_finite(name):
    world = World(load_scene(name))
    world.step(60)
    assert world.is_finite()
