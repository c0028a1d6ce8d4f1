"""A stable counting sort by small non-negative integer keys, O(n + n_keys): the broad phase's
pairs put in (i, j) order and the solver's arbiters grouped by level."""
import numba
import numpy as np


@numba.njit(cache=True)
def counting_order(keys, n_keys):
    """(order, starts): the indices of `keys` (each below n_keys) sorted by key, equal keys in
    their original order; key k's are order[starts[k]:starts[k + 1]]."""
    starts = np.zeros(n_keys + 1, np.int64)
    for i in range(keys.shape[0]):
        starts[np.uint64(keys[i]) + np.uint64(1)] += 1
    for k in range(n_keys):
        starts[k + 1] += starts[k]
    fill = starts[:n_keys].copy()
    order = np.empty(keys.shape[0], np.int64)
    for i in range(keys.shape[0]):
        key = np.uint64(keys[i])
        order[np.uint64(fill[key])] = i
        fill[key] += 1
    return order, starts
