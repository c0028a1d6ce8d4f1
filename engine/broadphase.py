"""Broad phase: the body pairs whose bounding boxes overlap, by sweep and prune.

Box2D-Lite tests all n^2 pairs; a box pair can only produce contacts when its axis-aligned
bounds overlap, so collecting those pairs and sorting them by (lower, higher) index gives the
same arbiters in the same order in O(n log n + pairs). The sweep runs along whichever axis the
bodies are spread over most (x for a pyramid, y for a tall stack), so few bounds overlap along it.

The one-call box2d-lite step keeps its pairs between steps instead (`cached_pairs`, below).
"""
import numba
import numpy as np

from engine.counting_sort import counting_order
from engine.flat_views import view2

# Widen every bound a little so that touching boxes (separation exactly 0, which Box2D-Lite
# counts as contact) are never lost to rounding in the bound computation.
BOUND_MARGIN = 1e-9


@numba.njit(cache=True)
def rotations(angle):
    """(cos, sin) of each body's rotation, for the bounds and the narrow phase of one step."""
    cos = np.empty(angle.shape[0])
    sin = np.empty(angle.shape[0])
    for i in range(angle.shape[0]):
        cos[i] = np.cos(angle[i])
        sin[i] = np.sin(angle[i])
    return cos, sin


@numba.njit(cache=True)
def rotated_bounds(pos, cos, sin, half, margin):
    """Axis-aligned bounds (n, 4): min x, min y, max x, max y, each widened by margin[i]; cos, sin:
    of each body's rotation (`rotations`, once per step)."""
    n = pos.shape[0]
    out = np.empty((n, 4))
    for i in range(n):
        c = abs(cos[i])
        s = abs(sin[i])
        ex = c * half[i, 0] + s * half[i, 1]
        ey = s * half[i, 0] + c * half[i, 1]
        pad = BOUND_MARGIN * (1.0 + ex + ey) + margin[i]
        out[i, 0] = pos[i, 0] - ex - pad
        out[i, 1] = pos[i, 1] - ey - pad
        out[i, 2] = pos[i, 0] + ex + pad
        out[i, 3] = pos[i, 1] + ey + pad
    return out


@numba.njit(cache=True)
def sweep_axes(pos):
    """Bound columns (sweep min, sweep max, other min, other max): sweep along the axis with
    the larger spread of body centres."""
    spread_x = pos[:, 0].max() - pos[:, 0].min() if pos.shape[0] else 0.0
    spread_y = pos[:, 1].max() - pos[:, 1].min() if pos.shape[0] else 0.0
    if spread_x >= spread_y:
        return 0, 2, 1, 3
    return 1, 3, 0, 2


@numba.njit(cache=True)
def overlapping_pairs(pos, cos, sin, half, inv_mass, margin):
    """Pairs (k, 2) with i < j, sorted by (i, j), whose bounds overlap; static-static skipped.
    cos, sin: of each body's rotation (`rotations`), which the narrow phase reads too.

    margin[i] widens body i's bound: a method that creates contacts ahead of time (soft-step's
    speculative contacts) needs the pairs that may touch within the step; box2d-lite passes 0.
    """
    return sweep_pairs(rotated_bounds(pos, cos, sin, half, margin), sweep_axes(pos), inv_mass)


@numba.njit(cache=True)
def sweep_pairs(box, axes, inv_mass):
    """The pairs (k, 2), sorted by (i, j), whose bounds box (n, 4) overlap; static-static skipped.
    axes: sweep_axes' bound columns."""
    n = box.shape[0]
    lo_s, hi_s, lo_o, hi_o = axes
    order = np.argsort(box[:, lo_s], kind="mergesort")
    start = np.empty(n)  # each body's sweep-axis start, in sweep order
    for a in range(n):
        start[a] = box[np.uint64(order[a]), lo_s]
    capacity = 4 * n + 16
    found = np.empty((capacity, 2), dtype=np.int64)
    count = 0
    for a in range(n):
        i = np.uint64(order[a])
        end = box[i, hi_s]
        for b in range(a + 1, n):
            # Sorted by start: once a body starts past this one's end, so do the rest (a NaN
            # end or start pairs with nothing along the axis, as its comparisons are false).
            if not start[b] <= end:
                break
            j = np.uint64(order[b])
            if box[j, lo_o] > box[i, hi_o] or box[i, lo_o] > box[j, hi_o]:
                continue
            if inv_mass[i] == 0.0 and inv_mass[j] == 0.0:
                continue
            if count == capacity:
                found = _grown_pairs(found, count)
                capacity = found.shape[0]
            found[count, 0] = min(i, j)
            found[count, 1] = max(i, j)
            count += 1
    return _in_pair_order(found, count, n)


@numba.njit(cache=True)
def _grown_pairs(found, count):
    grown = np.empty((2 * found.shape[0], 2), dtype=np.int64)
    grown[:count] = found[:count]
    return grown


# Up to this many pairs, insertion beats the two counting passes (O(n) each, with their arrays).
SMALL_SORT = 32


@numba.njit(cache=True)
def _in_pair_order(found, count, n):
    """found[:count] (lo, hi) pairs sorted by (lo, hi): by hi, then stably by lo, in O(pairs + n);
    a few pairs (a requery's) by insertion in place, which skips the counting passes over n."""
    if count <= SMALL_SORT:
        for a in range(1, count):
            lo, hi = found[a, 0], found[a, 1]
            b = a
            while b > 0 and (found[b - 1, 0] > lo or (found[b - 1, 0] == lo and found[b - 1, 1] > hi)):
                found[b, 0], found[b, 1] = found[b - 1, 0], found[b - 1, 1]
                b -= 1
            found[b, 0], found[b, 1] = lo, hi
        return found[:count]
    by_hi, _ = counting_order(found[:count, 1], n)
    by_lo, _ = counting_order(found[by_hi, 0], n)
    return found[by_hi[by_lo]]


# ------------------------------------------------------------------ the pair cache
# The one-call box2d-lite step keeps last step's candidate pairs, found on "fat" bounds (each
# moving body's bound widened by FAT_FRACTION of its larger half-extent and stretched along its
# free flight over AHEAD_STEPS steps, velocity and gravity), and reuses them while every body's bound still
# lies inside its fat one: any pair whose bounds overlap now had overlapping fat bounds then, so
# the kept list is a superset of overlapping_pairs' pairs, in the same (i, j) order. The narrow
# phase makes no arbiter for a pair that does not touch, so the arbiters are the same, bit for
# bit. Bodies that left their fat bound are queried again alone (a few), or all pairs are found
# again by the sweep (many).
FAT_FRACTION = 0.1
# ... and stretched by the distance the body would fly in this many steps. Gravity's share keeps
# falling debris inside its bound for longer, so fewer steps query it again.
AHEAD_STEPS = 4.0
# Past this share of escaped bodies, the sweep over every fat bound is cheaper than queries.
REBUILD_SHARE = 0.125
# The cache is one int64 array: a header, then room for pairs (lo, hi). The header says how many
# pairs it holds, whether they are valid, and how many a step needed that did not fit (the
# method grows the array before the next step).
CACHE_COUNT, CACHE_VALID, CACHE_NEEDED, CACHE_HEADER = 0, 1, 2, 3


def new_pair_cache(n):
    """(fat bounds (n, 4), cache array) for n bodies: empty and invalid, so the first step sweeps."""
    return np.zeros((n, 4)), np.zeros(CACHE_HEADER + 2 * (4 * n + 16), dtype=np.int64)


def grown_pair_cache(cache):
    """The cache with room for what the last step needed (invalid: the next step sweeps)."""
    return np.zeros(CACHE_HEADER + 2 * (2 * int(cache[CACHE_NEEDED]) + 16), dtype=np.int64)


@numba.njit(cache=True)
def _fatten(box, i, half, inv_mass, flight, fat):
    """Body i's fat bound: its bound widened by the pad, and stretched on the side it moves to by
    its free flight over AHEAD_STEPS steps, velocity and gravity (`flight`: (vel, dt, gx, gy))."""
    vel, dt, gx, gy = flight
    t = AHEAD_STEPS * dt
    if inv_mass[i] == 0.0:
        pad = fall = 0.0
    else:
        pad, fall = FAT_FRACTION * max(half[i, 0], half[i, 1]), 0.5 * t * t
    rx = t * vel[i, 0] + fall * gx
    ry = t * vel[i, 1] + fall * gy
    fat[i, 0] = box[i, 0] - pad + min(rx, 0.0)
    fat[i, 1] = box[i, 1] - pad + min(ry, 0.0)
    fat[i, 2] = box[i, 2] + pad + max(rx, 0.0)
    fat[i, 3] = box[i, 3] + pad + max(ry, 0.0)


@numba.njit(cache=True)
def cached_pairs(pos, cos, sin, half, inv_mass, margin, fat, cache, vel, dt, gx, gy):
    """overlapping_pairs' pairs or a superset of them, in (i, j) order, from the pair cache
    (fat bounds, cache array: new_pair_cache), which it updates. cos, sin: of each rotation;
    vel, dt and gravity (gx, gy) stretch a rebuilt fat bound along its body's flight."""
    n = pos.shape[0]
    box = rotated_bounds(pos, cos, sin, half, margin)
    scale = AHEAD_STEPS * dt
    valid = cache[CACHE_VALID] != 0
    # One pass: every bound and flight finite, and which bounds left their fat ones.
    escaped = np.empty(n, np.bool_)
    n_escaped = 0
    for i in range(n):
        if not (np.isfinite(box[i, 0]) and np.isfinite(box[i, 1]) and np.isfinite(box[i, 2])
                and np.isfinite(box[i, 3]) and np.isfinite(scale * vel[i, 0]) and np.isfinite(scale * vel[i, 1])):
            # A body gone to infinity or NaN: exactly the sweep's pairs (a superset could
            # collide non-finite pairs the sweep never offers, and NaN fat bounds could lose
            # pairs), and the cache starts again.
            cache[CACHE_VALID] = 0
            return sweep_pairs(box, sweep_axes(pos), inv_mass)
        out = valid and not (box[i, 0] >= fat[i, 0] and box[i, 1] >= fat[i, 1]
                             and box[i, 2] <= fat[i, 2] and box[i, 3] <= fat[i, 3])
        escaped[i] = out
        n_escaped += out
    if not valid:
        n_escaped = n
    elif n_escaped == 0:
        count = cache[CACHE_COUNT]
        return view2(cache, CACHE_HEADER, count, 2)
    flight = (vel, dt, gx, gy)
    if n_escaped > REBUILD_SHARE * n:
        for i in range(n):
            _fatten(box, i, half, inv_mass, flight, fat)
        pairs = sweep_pairs(fat, sweep_axes(pos), inv_mass)
    else:
        pairs = _requery(escaped, n_escaped, box, half, inv_mass, flight, fat, cache)
    count = pairs.shape[0]
    if CACHE_HEADER + 2 * count <= cache.shape[0]:
        cache[CACHE_HEADER:CACHE_HEADER + 2 * count] = pairs.reshape(2 * count)
        cache[CACHE_COUNT] = count
        cache[CACHE_VALID] = 1
    else:
        cache[CACHE_VALID] = 0
        cache[CACHE_NEEDED] = count
    return pairs


@numba.njit(cache=True)
def _requery(escaped, n_escaped, box, half, inv_mass, flight, fat, cache):
    """The cached pairs with those of the escaped bodies found again against every fat bound:
    the kept pairs and the new ones, each sorted, merged."""
    n = box.shape[0]
    for i in range(n):
        if escaped[i]:
            _fatten(box, i, half, inv_mass, flight, fat)
    found = np.empty((4 * n_escaped + 16, 2), dtype=np.int64)
    count = 0
    for e in range(n):
        if not escaped[e]:
            continue
        lx, ly, hx, hy = fat[e, 0], fat[e, 1], fat[e, 2], fat[e, 3]
        static = inv_mass[e] == 0.0
        for j in range(n):
            # The overlap first, without short cuts (one well-predicted branch per body); the rare
            # overlapping ones then skip e itself, a pair of two escaped bodies found from its
            # lower one already, and static pairs.
            if (fat[j, 0] > hx) | (lx > fat[j, 2]) | (fat[j, 1] > hy) | (ly > fat[j, 3]):
                continue
            if j == e or (escaped[j] and j < e) or (static and inv_mass[j] == 0.0):
                continue
            if count == found.shape[0]:
                found = _grown_pairs(found, count)
            found[count, 0] = min(e, j)
            found[count, 1] = max(e, j)
            count += 1
    found = _in_pair_order(found, count, n)
    old_count = cache[CACHE_COUNT]
    old = view2(cache, CACHE_HEADER, old_count, 2)
    out = np.empty((old_count + count, 2), dtype=np.int64)
    k = 0
    a = 0
    for b in range(old_count + 1):
        # Every found pair that sorts before the next kept one goes first.
        if b < old_count and (escaped[old[b, 0]] or escaped[old[b, 1]]):
            continue
        while a < count and (b == old_count or found[a, 0] < old[b, 0]
                             or (found[a, 0] == old[b, 0] and found[a, 1] < old[b, 1])):
            out[k, 0] = found[a, 0]
            out[k, 1] = found[a, 1]
            k += 1
            a += 1
        if b < old_count:
            out[k, 0] = old[b, 0]
            out[k, 1] = old[b, 1]
            k += 1
    return out[:k]
