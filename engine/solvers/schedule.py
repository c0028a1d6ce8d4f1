"""An order for the sequential-impulse passes that keeps Box2D-Lite's results bit for bit: arbiters
that share no dynamic body commute, so each level's arbiters are independent."""
import numba
import numpy as np


@numba.njit(cache=True)
def level_order(body1, body2, inv_mass, n_bodies):
    """(order, level_starts): arbiter indices grouped by level; level k is
    order[level_starts[k]:level_starts[k + 1]], in original order within a level."""
    n = body1.shape[0]
    last = np.zeros(n_bodies, np.int64)
    level = np.empty(n, np.uint64)
    top = 0
    for a in range(n):
        b1 = np.uint64(body1[a])
        b2 = np.uint64(body2[a])
        lv = 0
        if inv_mass[b1] != 0.0:
            lv = last[b1]
        if inv_mass[b2] != 0.0 and last[b2] > lv:
            lv = last[b2]
        lv += 1
        level[a] = lv
        if inv_mass[b1] != 0.0:
            last[b1] = lv
        if inv_mass[b2] != 0.0:
            last[b2] = lv
        if lv > top:
            top = lv
    # Counting sort by level (stable).
    starts = np.zeros(top + 2, np.int64)
    for a in range(n):
        starts[level[a]] += 1
    running = 0
    for lv in range(top + 2):
        here = starts[lv]
        starts[lv] = running
        running += here
    fill = starts.copy()
    order = np.empty(n, np.int64)
    for a in range(n):
        order[np.uint64(fill[level[a]])] = a
        fill[level[a]] += 1
    return order, starts[1:]


@numba.njit(cache=True)
def masked_levels(body1, body2, inv_mass, n_bodies, mask):
    """level_order restricted to the arbiters in `mask`: (todo, starts), level k being
    todo[starts[k]:starts[k + 1]]."""
    order, starts = level_order(body1, body2, inv_mass, n_bodies)
    todo = np.empty(order.shape[0], np.int64)
    todo_starts = np.empty(starts.shape[0], np.int64)
    n_todo = 0
    for lv in range(starts.shape[0] - 1):
        todo_starts[lv] = n_todo
        for k in range(starts[lv], starts[lv + 1]):
            a = np.uint64(order[k])
            if mask[a]:
                todo[n_todo] = a
                n_todo += 1
    todo_starts[starts.shape[0] - 1] = n_todo
    return todo, todo_starts
