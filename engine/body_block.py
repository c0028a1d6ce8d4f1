"""A world's per-body arrays as views on one float64 block, so that the one-call step takes them
as one argument: numba's dispatch types and unboxes every array argument of every call
(docs/notes/2026-12-17-session-12.md).

Each field is one contiguous block of n bodies, in FIELDS' order, so every view is C-contiguous
and the kernels see the same array types as before.
"""
import numba
import numpy as np

from engine.flat_views import view2
from engine.integrate import Bodies

# (name, numbers per body), in storage order.
FIELDS = (("pos", 2), ("angle", 1), ("vel", 2), ("angvel", 1), ("half", 2), ("inv_mass", 1),
          ("inv_inertia", 1), ("friction", 1))
WIDTH = sum(width for _, width in FIELDS)


def new_block(n):
    """(block, {name: view}) for n bodies, zeros."""
    block = np.zeros(n * WIDTH)
    views, start = {}, 0
    for name, width in FIELDS:
        view = block[start:start + n * width]
        views[name] = view.reshape((n, width)) if width > 1 else view
        start += n * width
    return block, views


@numba.njit(cache=True)
def body_arrays(block):
    """(Bodies, half, friction): the block's views inside a kernel, FIELDS spelled out."""
    n = block.shape[0] // WIDTH
    bodies = Bodies(view2(block, 0, n, 2), block[2 * n:3 * n], view2(block, 3 * n, n, 2), block[5 * n:6 * n],
                    block[8 * n:9 * n], block[9 * n:10 * n])
    return bodies, view2(block, 6 * n, n, 2), block[10 * n:11 * n]


@numba.njit(cache=True)
def all_finite(block):
    """Whether every number of a block is finite (a kernel: NumPy's isfinite and all cost 2 us a
    call, which a step request pays twice)."""
    for value in block:
        if not np.isfinite(value):
            return False
    return True
