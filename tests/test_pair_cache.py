"""The one-call step's pair cache (engine/broadphase.cached_pairs): always a sorted superset of
the sweep's pairs, whatever moves, so the arbiters stay bit for bit those of the sweep."""
import numpy as np
import pytest

from engine import World, load_scene
from engine.broadphase import (CACHE_COUNT, CACHE_HEADER, CACHE_NEEDED, CACHE_VALID, cached_pairs, grown_pair_cache,
                               new_pair_cache, overlapping_pairs, rotations)


def _check_superset(world, fat, cache):
    margin = np.zeros(world.n_bodies)
    pairs = cached_pairs(world.pos, *rotations(world.angle), world.half, world.inv_mass, margin, fat, cache,
                         world.vel, world.dt)
    tight = overlapping_pairs(world.pos, *rotations(world.angle), world.half, world.inv_mass, margin)
    keys = pairs[:, 0] * world.n_bodies + pairs[:, 1]
    assert np.all(pairs[:, 0] < pairs[:, 1]) and np.all(np.diff(keys) > 0), "sorted, no duplicates"
    assert set(map(tuple, tight.tolist())) <= set(map(tuple, pairs.tolist()))
    assert not np.any((world.inv_mass[pairs[:, 0]] == 0.0) & (world.inv_mass[pairs[:, 1]] == 0.0))
    return pairs


@pytest.mark.parametrize("name", ["bomb_pyramid", "bomb_stack", "overlap", "bullet", "dominos"])
def test_the_cached_pairs_hold_every_overlapping_pair(name):
    world = World(load_scene(name))
    fat, cache = new_pair_cache(world.n_bodies)
    for step in range(200):
        _check_superset(world, fat, cache)
        world.step()
        if step == 120 and world.inv_mass.max() > 0.0:
            # A teleport: the moved body leaves its fat bound and is queried again.
            body = int(np.flatnonzero(world.inv_mass)[-1])
            world.set_body(body, position=(world.pos[0] + np.array([0.0, 1.0])).tolist())
    assert cache[CACHE_VALID] == 1


def test_a_cache_too_small_sweeps_and_says_how_much_room_it_needs():
    world = World(load_scene("pyramid_6"))
    world.step(60)
    fat, cache = new_pair_cache(world.n_bodies)
    small = np.zeros(CACHE_HEADER + 4, dtype=np.int64)
    pairs = _check_superset(world, fat, small)
    assert small[CACHE_VALID] == 0 and small[CACHE_NEEDED] == pairs.shape[0]
    grown = grown_pair_cache(small)
    _check_superset(world, fat, grown)
    assert grown[CACHE_VALID] == 1 and grown[CACHE_COUNT] == pairs.shape[0]


def test_the_one_call_step_grows_its_cache_and_stays_the_separate_calls():
    scene = load_scene("pyramid_11")
    one, separate = World(scene), World(scene)
    separate.separate_calls = True
    one.method._pair_cache = np.zeros(CACHE_HEADER + 2, dtype=np.int64)
    for _ in range(40):
        one.step()
        separate.step()
        assert np.array_equal(one.pos, separate.pos) and np.array_equal(one.angvel, separate.angvel)
        for x, y in zip(one.arbiters, separate.arbiters):
            assert np.array_equal(x, y)
    assert one.method._pair_cache[CACHE_VALID] == 1


def test_a_non_finite_body_gets_exactly_the_sweeps_pairs():
    world = World(load_scene("pyramid_6"))
    world.step(30)
    fat, cache = new_pair_cache(world.n_bodies)
    _check_superset(world, fat, cache)
    for array, bad in ((world.pos, np.nan), (world.pos, np.inf), (world.vel, np.nan)):
        array[3, 0] = bad
        margin = np.zeros(world.n_bodies)
        pairs = cached_pairs(world.pos, *rotations(world.angle), world.half, world.inv_mass, margin, fat, cache,
                             world.vel, world.dt)
        tight = overlapping_pairs(world.pos, *rotations(world.angle), world.half, world.inv_mass, margin)
        assert np.array_equal(pairs, tight) and cache[CACHE_VALID] == 0
