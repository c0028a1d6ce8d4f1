"""Broad phase: the body pairs whose bounding boxes overlap, by sweep and prune.

Box2D-Lite tests all n^2 pairs; a box pair can only produce contacts when its axis-aligned
bounds overlap, so collecting those pairs and sorting them by (lower, higher) index gives the
same arbiters in the same order in O(n log n + pairs). The sweep runs along whichever axis the
bodies are spread over most (x for a pyramid, y for a tall stack), so few bounds overlap along it.
"""
import numba
import numpy as np

# Widen every bound a little so that touching boxes (separation exactly 0, which Box2D-Lite
# counts as contact) are never lost to rounding in the bound computation.
BOUND_MARGIN = 1e-9


@numba.njit(cache=True)
def bounds(pos, angle, half, margin):
    """Axis-aligned bounds (n, 4): min x, min y, max x, max y, each widened by margin[i]."""
    n = pos.shape[0]
    out = np.empty((n, 4))
    for i in range(n):
        c = abs(np.cos(angle[i]))
        s = abs(np.sin(angle[i]))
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
def overlapping_pairs(pos, angle, half, inv_mass, margin):
    """Pairs (k, 2) with i < j, sorted by (i, j), whose bounds overlap; static-static skipped.

    margin[i] widens body i's bound: a method that creates contacts ahead of time (soft-step's
    speculative contacts) needs the pairs that may touch within the step; box2d-lite passes 0.
    """
    n = pos.shape[0]
    box = bounds(pos, angle, half, margin)
    lo_s, hi_s, lo_o, hi_o = sweep_axes(pos)
    order = np.argsort(box[:, lo_s], kind="mergesort")
    capacity = 4 * n + 16
    keys = np.empty(capacity, dtype=np.int64)
    count = 0
    active = np.empty(n, dtype=np.int64)
    n_active = 0
    for idx in range(n):
        i = order[idx]
        # Drop bodies whose bound ends before this one starts.
        kept = 0
        for a in range(n_active):
            j = active[a]
            if box[j, hi_s] >= box[i, lo_s]:
                active[kept] = j
                kept += 1
        n_active = kept
        for a in range(n_active):
            j = active[a]
            if box[j, lo_o] > box[i, hi_o] or box[i, lo_o] > box[j, hi_o]:
                continue
            if inv_mass[i] == 0.0 and inv_mass[j] == 0.0:
                continue
            lo, hi = (i, j) if i < j else (j, i)
            if count == capacity:
                grown = np.empty(2 * capacity, dtype=np.int64)
                grown[:count] = keys[:count]
                keys = grown
                capacity *= 2
            keys[count] = lo * n + hi
            count += 1
        active[n_active] = i
        n_active += 1
    keys = np.sort(keys[:count])
    pairs = np.empty((count, 2), dtype=np.int64)
    for k in range(count):
        pairs[k, 0] = keys[k] // n
        pairs[k, 1] = keys[k] % n
    return pairs


def all_pairs(n, inv_mass):
    """Every pair Box2D-Lite would test, in its order; the reference the fast path is checked against."""
    i, j = np.triu_indices(n, k=1)
    keep = ~((inv_mass[i] == 0.0) & (inv_mass[j] == 0.0))
    return np.stack([i[keep], j[keep]], axis=1).astype(np.int64)
