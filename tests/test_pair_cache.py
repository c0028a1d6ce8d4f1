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
                         world.vel, world.dt, *world.gravity.tolist())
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
    overflowed = 0
    for _ in range(60):
        before = one.method._pair_cache
        grow = before[CACHE_VALID] == 0 and before[CACHE_NEEDED] > 0
        one.step()
        separate.step()
        assert np.array_equal(one.pos, separate.pos) and np.array_equal(one.angvel, separate.angvel)
        for x, y in zip(one.arbiters, separate.arbiters):
            assert np.array_equal(x, y)
        if grow:
            # The step after an overflow ran on a cache grown to fit, and kept its pairs.
            overflowed += 1
            cache = one.method._pair_cache
            assert cache.shape[0] > before.shape[0] and cache[CACHE_VALID] == 1
    assert overflowed >= 2


def test_a_non_finite_body_gets_exactly_the_sweeps_pairs():
    world = World(load_scene("pyramid_6"))
    world.step(30)
    fat, cache = new_pair_cache(world.n_bodies)
    _check_superset(world, fat, cache)
    for array, bad in ((world.pos, np.nan), (world.pos, np.inf), (world.vel, np.nan)):
        array[3, 0] = bad
        margin = np.zeros(world.n_bodies)
        pairs = cached_pairs(world.pos, *rotations(world.angle), world.half, world.inv_mass, margin, fat, cache,
                             world.vel, world.dt, *world.gravity.tolist())
        tight = overlapping_pairs(world.pos, *rotations(world.angle), world.half, world.inv_mass, margin)
        assert np.array_equal(pairs, tight) and cache[CACHE_VALID] == 0


def _all_pairs_overlapping(box, inv_mass):
    """Every pair whose sweep-axis intervals overlap (the earlier start's end at or past the
    later start, comparisons with NaN false) and whose other-axis intervals are not separated
    (comparisons with NaN false, so not separated), static-static skipped: what a sweep finds,
    by brute force in Python."""
    n = box.shape[0]
    out = set()
    for i in range(n):
        for j in range(i + 1, n):
            if inv_mass[i] == 0.0 and inv_mass[j] == 0.0:
                continue
            if np.isnan(box[i, 0]) or np.isnan(box[j, 0]):
                continue  # a NaN start sorts last and is started past by every end
            first, second = (i, j) if (box[i, 0], i) <= (box[j, 0], j) else (j, i)
            if not box[second, 0] <= box[first, 2]:
                continue
            if box[j, 1] > box[i, 3] or box[i, 1] > box[j, 3]:
                continue
            out.add((i, j))
    return out


@pytest.mark.parametrize("seed", range(40))
def test_the_sweep_finds_exactly_the_overlapping_pairs(seed):
    from engine.broadphase import sweep_pairs

    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 40))
    low = rng.choice([0.0, 0.5, 1.0, 2.0], size=(n, 2)) + rng.integers(0, 6, size=(n, 2)) * rng.random()
    box = np.concatenate([low, low + rng.choice([0.0, 0.5, 1.0, 3.0], size=(n, 2))], axis=1)
    if seed % 4 == 1:
        # Bodies gone to infinity or NaN, as the fallback sweep of cached_pairs sees them.
        box[rng.random((n, 4)) < 0.1] = np.nan
        box[rng.random((n, 4)) < 0.05] = np.inf
        box[rng.random((n, 4)) < 0.05] = -np.inf
    inv_mass = np.where(rng.random(n) < 0.2, 0.0, 1.0)
    pairs = sweep_pairs(box, (0, 2, 1, 3), inv_mass)
    keys = pairs[:, 0] * n + pairs[:, 1]
    assert np.all(pairs[:, 0] < pairs[:, 1]) and np.all(np.diff(keys) > 0), "sorted, no duplicates"
    assert set(map(tuple, pairs.tolist())) == _all_pairs_overlapping(box, inv_mass)
