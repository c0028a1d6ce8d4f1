"""Sleeping islands: resting islands leave the step, and wake whole when disturbed."""
import numpy as np
import pytest

from engine import SceneError, World, scene_from_dict
from engine.catalog import scene_dict
from engine.scene import read_json

BOX = {"size": [1, 1], "mass": 50.0, "friction": 0.2, "rotation": 0, "velocity": [0, 0],
       "angular_velocity": 0}


def sleepy(name, extra_bodies=(), **options):
    data = scene_dict(name)
    data["bodies"] += [dict(BOX, **b) for b in extra_bodies]
    data["solver"] = {"method": "box2d-lite", "sleep": True, **options}
    return scene_from_dict(data)


def settle(world, limit=600):
    for _ in range(limit):
        world.step()
        if not world.sleep.any_awake:
            return world
    raise AssertionError("the scene never fell asleep")


class CountingSolver:
    def __init__(self, inner):
        self.inner, self.calls = inner, 0

    def solve(self, world):
        self.calls += 1
        return self.inner.solve(world)


def test_a_stack_falls_asleep_and_then_costs_no_solve():
    world = settle(World(sleepy("tall_stack_3")))
    assert world.sleep.sleeping_bodies == 3
    assert np.all(world.vel == 0.0) and np.all(world.angvel == 0.0)
    counting = CountingSolver(world.solver)
    world.solver = counting
    before = world.pos.copy(), world.arbiters.pn.copy()
    stats = world.step(100)
    assert counting.calls == 0
    assert np.array_equal(world.pos, before[0]) and np.array_equal(world.arbiters.pn, before[1])
    assert stats["asleep"] == stats["arbiters"] == 3 and stats["iterated"] == 0


def test_a_bomb_wakes_the_island_it_touches_and_only_it():
    # A stack, and a box resting far to the side: two islands (the floor links nothing).
    world = settle(World(sleepy("tall_stack_3", [{"position": [-30.0, 0.5]}])))
    bomb = world.n_bodies - 1
    world.set_body(bomb, position=(0.0, 6.0), velocity=(0.0, -10.0))
    assert world.sleep.awake[bomb] and world.sleep.sleeping_bodies == 3
    woke_at = None
    for k in range(60):
        world.step()
        if world.sleep.sleeping_bodies == 0:
            woke_at = k
            break
    assert woke_at is not None, "the stack never woke"
    # Whole: every box of the stack wakes in the step the bomb first touches the top one.
    assert world.sleep.awake[1:4].all()
    top_before = world.pos[3, 1]
    world.step(5)
    assert world.pos[3, 1] < top_before  # the impact pushes the stack down


def test_a_user_change_wakes_the_whole_island():
    world = settle(World(sleepy("tall_stack_3", [{"position": [-30.0, 0.5]}])))
    world.wake(2)  # the middle box of the stack
    assert world.sleep.awake[1:4].all() and not world.sleep.awake[4]
    world = settle(world)
    world.set_body(3, velocity=(2.0, 0.0))
    assert world.sleep.awake[1:4].all() and not world.sleep.awake[4]
    assert world.vel[3, 0] == 2.0


def test_a_direct_write_to_the_state_wakes_the_island_too():
    world = settle(World(sleepy("tall_stack_3")))
    world.vel[1] = (0.0, 3.0)  # a kick from below, written straight into the arrays
    world.step()
    assert world.sleep.awake[1:4].all()
    assert world.pos[1, 1] > 0.5


def test_nothing_sleeps_while_moving():
    # A swinging pendulum, and a box sliding without friction at 0.5 m/s beside a resting one.
    pendulum = World(sleepy("pendulum"))
    for _ in range(600):
        pendulum.step()
        assert pendulum.sleep.sleeping_bodies == 0
    world = World(sleepy("single_box", [{"position": [-20.0, 0.5], "velocity": [0.5, 0.0],
                                         "friction": 0.0}]))
    for _ in range(300):
        world.step()
        assert world.sleep.awake[2]
        assert world.vel[2, 0] > 0.4
    # The resting box is its own island and sleeps beside the moving one.
    assert not world.sleep.awake[1]


def test_sleeping_changes_nothing_before_the_first_island_sleeps(reference_dir):
    data = read_json(reference_dir / "bomb_box_-25.json.gz")
    data["solver"] = {"method": "box2d-lite", "sleep": True}
    world = World(scene_from_dict(data))
    for frame in data["frames"]:
        world.step()
        if world.sleep.sleeping_bodies:
            break
        assert np.abs(world.pos - np.array(frame["position"])).max() <= 1e-6
    # The 200 kg box rests for half a second before the bomb arrives (step 34).
    assert world.step_count == 31


def test_a_sleeping_arbiter_keeps_its_impulses_and_is_not_solved():
    world = settle(World(sleepy("tall_stack_3", [{"position": [-30.0, 0.5]}])))
    in_stack = world.arbiters.body2 != 4
    stack_impulses = world.arbiters.pn[in_stack].copy()
    world.set_body(4, velocity=(1.0, 0.0))
    stats = world.step()
    assert np.array_equal(world.arbiter_awake, world.arbiters.body2 == 4)
    assert stats["asleep"] == 3 and stats["iterated"] == 1
    assert np.array_equal(world.arbiters.pn[world.arbiters.body2 != 4], stack_impulses)


def test_thresholds_are_used():
    eager = settle(World(sleepy("single_box", sleep_time=0.1)))
    patient = settle(World(sleepy("single_box", sleep_time=1.0)))
    assert eager.step_count < patient.step_count
    never = World(sleepy("single_box", sleep_linear_speed=0.0, sleep_angular_speed=0.0))
    never.step(300)
    assert never.sleep.sleeping_bodies == 0


def test_sleep_with_adaptive_iterations():
    world = settle(World(sleepy("pyramid_5", adaptive=True)))
    assert world.sleep.sleeping_bodies == 15


@pytest.mark.parametrize("options, field", [
    ({"sleep": 1}, "solver.sleep"),
    ({"sleep": True, "sleep_time": 0}, "solver.sleep_time"),
    ({"sleep": True, "sleep_linear_speed": -1}, "solver.sleep_linear_speed"),
    ({"sleep": True, "sleep_angular_speed": "fast"}, "solver.sleep_angular_speed"),
    ({"sleep_time": 1.0}, "solver.sleep_time"),
])
def test_bad_sleep_options_name_the_field(options, field):
    data = scene_dict("single_box")
    data["solver"] = {"method": "box2d-lite", **options}
    with pytest.raises(SceneError) as err:
        scene_from_dict(data)
    assert err.value.field == field


@pytest.mark.parametrize("call, field", [
    (lambda w: w.wake(7), "body"), (lambda w: w.wake("1"), "body"), (lambda w: w.wake(True), "body"),
    (lambda w: w.set_body(1, velocity=(1.0, float("nan"))), "velocity[1]"),
    (lambda w: w.set_body(1, position=(1.0,)), "position"),
    (lambda w: w.set_body(1, rotation="a"), "rotation"),
    (lambda w: w.set_body(0, velocity=(1.0, 0.0)), "body"),
])
def test_bad_user_changes_name_the_field_and_change_nothing(call, field):
    world = settle(World(sleepy("single_box")))
    before = world.pos.copy(), world.vel.copy(), world.sleep.awake.copy()
    with pytest.raises(SceneError) as err:
        call(world)
    assert err.value.field == field
    assert np.array_equal(world.pos, before[0]) and np.array_equal(world.vel, before[1])
    assert np.array_equal(world.sleep.awake, before[2])


def test_wake_without_sleeping_is_harmless():
    world = World(scene_from_dict(scene_dict("single_box")))
    world.wake(1)
    world.set_body(1, position=(0.0, 2.0))
    assert world.pos[1, 1] == 2.0
