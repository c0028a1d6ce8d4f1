"""Arbiters: one per touching body pair, keeping its contacts (and their impulses) across steps.

Stored as a structure of arrays sorted by (body1, body2), the order Box2D-Lite solves them in.
Per-contact arrays have two slots; `count` says how many are in use.
"""
from collections import namedtuple

import numba
import numpy as np

from engine.collide import collide_boxes_rotated
from engine.flat_views import view2, view3
from engine.integrate import apply_impulse

Arbiters = namedtuple(
    "Arbiters",
    [
        "body1", "body2",      # (A,) int64, body1 < body2
        "count",               # (A,) int64, contacts in use: 1 or 2
        "friction",            # (A,) combined friction sqrt(mu1 mu2)
        "normal",              # (A, 2) from body1 to body2
        "position",            # (A, 2, 2) contact points
        "separation",          # (A, 2) negative when penetrating
        "feature",             # (A, 2) int64 feature ids
        "pn", "pt", "pnb",     # (A, 2) accumulated normal, tangent and bias impulses
        "mass_n", "mass_t",    # (A, 2) effective masses along normal and tangent
        "bias",                # (A, 2) position-correction velocity
        "r1", "r2",            # (A, 2, 2) lever arms from each body centre
    ],
)


def empty():
    return LAYOUT.views(np.empty(0))


@numba.njit(inline="always")
def _find(old, j, b1, b2):
    """Walk `old` (sorted by pair) on from j to the first arbiter not before (b1, b2)."""
    n_old = old.body1.shape[0]
    while j < n_old and (old.body1[j] < b1 or (old.body1[j] == b1 and old.body2[j] < b2)):
        j += 1
    return j


@numba.njit(inline="always")
def _inherit(old, j, b1, b2, new, k, count, warm_starting):
    """Warm start arbiter k of `new` (pair b1, b2): walk `old` (sorted) on from j to the pair and
    give each new contact the impulses of the old contact with its feature id; returns the walk's
    position for the next pair."""
    j = _find(old, j, b1, b2)
    if warm_starting and j < old.body1.shape[0] and old.body1[j] == b1 and old.body2[j] == b2:
        for c in range(count):
            for o in range(old.count[j]):
                if old.feature[j, o] == new.feature[k, c]:
                    new.pn[k, c] = old.pn[j, o]
                    new.pt[k, c] = old.pt[j, o]
                    new.pnb[k, c] = old.pnb[j, o]
                    break
    return j


@numba.njit(cache=True)
def prestep_contacts(arb, bodies, inv_dt, bias_factor, allowed_penetration, accumulate_impulses, mask=None):
    """Effective masses, lever arms and bias per contact; apply the warm-start impulses.
    Arbiters outside `mask` (asleep) are left as they are."""
    for a in range(arb.body1.shape[0]):
        if mask is not None and not mask[a]:
            continue
        b1 = np.uint64(arb.body1[a])
        b2 = np.uint64(arb.body2[a])
        nx = arb.normal[a, 0]
        ny = arb.normal[a, 1]
        tx, ty = ny, -nx
        im1, im2 = bodies.inv_mass[b1], bodies.inv_mass[b2]
        ii1, ii2 = bodies.inv_inertia[b1], bodies.inv_inertia[b2]
        for c in range(arb.count[a]):
            r1x = arb.position[a, c, 0] - bodies.pos[b1, 0]
            r1y = arb.position[a, c, 1] - bodies.pos[b1, 1]
            r2x = arb.position[a, c, 0] - bodies.pos[b2, 0]
            r2y = arb.position[a, c, 1] - bodies.pos[b2, 1]
            arb.r1[a, c, 0] = r1x
            arb.r1[a, c, 1] = r1y
            arb.r2[a, c, 0] = r2x
            arb.r2[a, c, 1] = r2y
            rn1 = r1x * nx + r1y * ny
            rn2 = r2x * nx + r2y * ny
            k_normal = im1 + im2
            k_normal += ii1 * ((r1x * r1x + r1y * r1y) - rn1 * rn1) + ii2 * ((r2x * r2x + r2y * r2y) - rn2 * rn2)
            arb.mass_n[a, c] = 1.0 / k_normal
            rt1 = r1x * tx + r1y * ty
            rt2 = r2x * tx + r2y * ty
            k_tangent = im1 + im2
            k_tangent += ii1 * ((r1x * r1x + r1y * r1y) - rt1 * rt1) + ii2 * ((r2x * r2x + r2y * r2y) - rt2 * rt2)
            arb.mass_t[a, c] = 1.0 / k_tangent
            arb.bias[a, c] = -bias_factor * inv_dt * min(0.0, arb.separation[a, c] + allowed_penetration)
            if accumulate_impulses:
                apply_impulse(bodies, b1, b2, arb.pn[a, c] * nx + arb.pt[a, c] * tx,
                              arb.pn[a, c] * ny + arb.pt[a, c] * ty, r1x, r1y, r2x, r2y)


# ----------------------------------------------------------------- flat storage
# A store of n rows as one flat float64 array: its float fields' blocks, then its int fields'
# blocks held as int64 bits (an int64 view of the array's tail), each block one contiguous run of
# n rows, in its layout's order. The one-call step (engine/solvers/whole_step.py) takes and hands
# back a step's arbiters this way: numba boxes each array a kernel returns (a new NumPy object
# and its type unpickled), one array for the store against sixteen for the namedtuple; World
# builds the namedtuple of views only when asked. The joints are held the same way
# (engine/joints.py).


class FlatLayout:
    """The flat blocks of a namedtuple `record`'s fields, each (name, shape after the row axis),
    in storage order: `float_fields` first, then `int_fields` (int64 bits)."""

    def __init__(self, record, int_fields, float_fields):
        self.record = record
        # (0 for the float64 part or 1 for the int64 one, name, numbers per row, shape) in
        # storage order.
        self.blocks = tuple((k, name, int(np.prod(shape, dtype=np.int64)), shape)
                            for k, fields in enumerate((float_fields, int_fields)) for name, shape in fields)
        assert sorted(name for _, name, _, _ in self.blocks) == sorted(record._fields)
        self.float_width = sum(width for k, _, width, _ in self.blocks if k == 0)
        self.int_width = sum(width for k, _, width, _ in self.blocks if k == 1)
        self.width = self.int_width + self.float_width

    def rows(self, store):
        return store.shape[0] // self.width

    def split(self, store):
        """(float64 part, int64 part) of a store: views."""
        n = self.rows(store)
        return store[:n * self.float_width], store[n * self.float_width:].view(np.int64)

    def views(self, store):
        """The record of NumPy views on a store, on the Python side (no numba boxing)."""
        n = self.rows(store)
        parts, starts, views = self.split(store), [0, 0], {}
        for k, name, width, shape in self.blocks:
            views[name] = parts[k][starts[k]:starts[k] + n * width].reshape((n, *shape))
            starts[k] += n * width
        return self.record(**views)

    def to_flat(self, record):
        """A copy of a record of arrays as a store."""
        parts = ([], [])
        for k, name, _, _ in self.blocks:
            parts[k].append(np.asarray(getattr(record, name), (np.float64, np.int64)[k]).ravel())
        return np.concatenate(parts[0] + [np.concatenate(parts[1]).view(np.float64)])


LAYOUT = FlatLayout(Arbiters, (("body1", ()), ("body2", ()), ("count", ()), ("feature", (2,))),
                    (("friction", ()), ("normal", (2,)), ("position", (2, 2)), ("separation", (2,)),
                     ("pn", (2,)), ("pt", (2,)), ("pnb", (2,)), ("mass_n", (2,)), ("mass_t", (2,)),
                     ("bias", (2,)), ("r1", (2, 2)), ("r2", (2, 2))))
INT_WIDTH = LAYOUT.int_width      # int64 numbers per arbiter: 1 + 1 + 1 + 2
FLOAT_WIDTH = LAYOUT.float_width  # float64 numbers per arbiter: 1 + 2 + 4 + 2 + 6 * 2 + 4 + 4
WIDTH = LAYOUT.width
# The float blocks collide writes (friction, normal, position, separation) come first.
COLLIDE_FLOATS = 9
assert [name for _, name, _, _ in LAYOUT.blocks[:4]] == ["friction", "normal", "position", "separation"]
assert sum(width for _, _, width, _ in LAYOUT.blocks[:4]) == COLLIDE_FLOATS
# Numbers per arbiter of each block, the int64 part's and the float64 part's, for copy_row.
FLOAT_BLOCKS = np.array([width for k, _, width, _ in LAYOUT.blocks if k == 0])
INT_BLOCKS = np.array([width for k, _, width, _ in LAYOUT.blocks if k == 1])


@numba.njit(cache=True)
def split_flat(store, float_width, width):
    """(float64 part, int64 part, rows) of a store of `width` numbers a row, `float_width` of them
    float64, inside a kernel: views."""
    n = store.shape[0] // width
    return store[:n * float_width], store[n * float_width:].view(np.int64), n


@numba.njit(cache=True)
def split_store(store):
    """split_flat of an arbiter store."""
    return split_flat(store, FLOAT_WIDTH, WIDTH)


@numba.njit(cache=True)
def from_flat(store):
    """The store as views (writes go to the store), inside a kernel: LAYOUT spelled out."""
    fl, it, n = split_store(store)
    return Arbiters(
        it[0:n], it[n:2 * n], it[2 * n:3 * n], fl[0:n], view2(fl, n, n, 2), view3(fl, 3 * n, n, 2, 2),
        view2(fl, 7 * n, n, 2), view2(it, 3 * n, n, 2), view2(fl, 9 * n, n, 2), view2(fl, 11 * n, n, 2),
        view2(fl, 13 * n, n, 2), view2(fl, 15 * n, n, 2), view2(fl, 17 * n, n, 2), view2(fl, 19 * n, n, 2),
        view3(fl, 21 * n, n, 2, 2), view3(fl, 25 * n, n, 2, 2),
    )


# What the warm-start merge reads of the last step's store: the pairs, counts, feature ids and
# impulses, as views without the other eleven blocks (each view costs a reference).
WarmStarts = namedtuple("WarmStarts", ["body1", "body2", "count", "feature", "pn", "pt", "pnb"])


@numba.njit(cache=True)
def warm_starts_from_flat(store):
    """from_flat's blocks that the warm-start merge reads (the same offsets)."""
    fl, it, n = split_store(store)
    return WarmStarts(it[0:n], it[n:2 * n], it[2 * n:3 * n], view2(it, 3 * n, n, 2), view2(fl, 9 * n, n, 2),
                      view2(fl, 11 * n, n, 2), view2(fl, 13 * n, n, 2))


@numba.njit(inline="always")
def copy_row(src, i, n_src, dst, k, n_dst, blocks):
    """Row i of every block of a flat array of n_src rows into row k of one of n_dst rows."""
    s = d = 0
    for width in blocks:
        dst[d + k * width:d + (k + 1) * width] = src[s + i * width:s + (i + 1) * width]
        s += n_src * width
        d += n_dst * width


@numba.njit(cache=True)
def update_arbiters(pairs, pos, cos, sin, half, friction, margin, old_store, warm_starting, awake=None):
    """Collide every candidate pair (sorted by (body1, body2), as the last step's store is, so the
    match is a merge walk) and carry each contact's impulses over from the old contact with its
    feature id when warm starting: this step's store and its views.

    margin[i] is body i's share of the speculative distance (zeros for box2d-lite). With `awake`
    (per body), a pair with no awake body keeps its old arbiter as it was. The narrow phase fills
    a scratch of the touching pairs first, so the store is made once at its final size."""
    old = warm_starts_from_flat(old_store)
    old_fl, old_it, _ = split_store(old_store)
    n_pairs = pairs.shape[0]
    # Per touching pair: normal, the two points and separations; its pair, count and features.
    found = np.empty((n_pairs, 8))
    ids = np.empty((n_pairs, 4), np.int64)  # count -1: a sleeping pair's old arbiter, ids[n, 2]
    n = 0
    j = 0
    for k in range(n_pairs):
        b1 = pairs[k, 0]
        b2 = pairs[k, 1]
        if awake is not None and not awake[b1] and not awake[b2]:
            j = _find(old, j, b1, b2)
            if j < old.body1.shape[0] and old.body1[j] == b1 and old.body2[j] == b2:
                ids[n, 0], ids[n, 1], ids[n, 2] = k, -1, j
                n += 1
            continue
        u1, u2 = np.uint64(b1), np.uint64(b2)
        (count, nx, ny, x0, y0, sep0, f0, x1, y1, sep1, f1) = collide_boxes_rotated(
            pos[u1, 0], pos[u1, 1], cos[u1], sin[u1], half[u1, 0], half[u1, 1],
            pos[u2, 0], pos[u2, 1], cos[u2], sin[u2], half[u2, 0], half[u2, 1], margin[u1] + margin[u2])
        if count == 0:
            continue
        found[n, 0], found[n, 1], found[n, 2], found[n, 3] = nx, ny, x0, y0
        found[n, 4], found[n, 5], found[n, 6], found[n, 7] = sep0, x1, y1, sep1
        ids[n, 0], ids[n, 1], ids[n, 2], ids[n, 3] = k, count, f0, f1
        n += 1
    store = np.empty(n * WIDTH)
    fl, it, _ = split_store(store)
    # pn, pt, pnb and the pre-step's blocks (mass_n to r2) follow collide's, and start at zero.
    fl[COLLIDE_FLOATS * n:] = 0.0
    new = from_flat(store)
    j = 0
    for a in range(n):
        k = np.uint64(ids[a, 0])
        b1 = pairs[k, 0]
        b2 = pairs[k, 1]
        count = ids[a, 1]
        if count == -1:
            copy_row(old_it, ids[a, 2], old.body1.shape[0], it, a, n, INT_BLOCKS)
            copy_row(old_fl, ids[a, 2], old.body1.shape[0], fl, a, n, FLOAT_BLOCKS)
            continue
        new.body1[a] = b1
        new.body2[a] = b2
        new.count[a] = count
        new.feature[a, 0] = ids[a, 2]
        new.feature[a, 1] = ids[a, 3]
        new.friction[a] = np.sqrt(friction[np.uint64(b1)] * friction[np.uint64(b2)])
        new.normal[a, 0] = found[a, 0]
        new.normal[a, 1] = found[a, 1]
        new.position[a, 0, 0] = found[a, 2]
        new.position[a, 0, 1] = found[a, 3]
        new.separation[a, 0] = found[a, 4]
        new.position[a, 1, 0] = found[a, 5]
        new.position[a, 1, 1] = found[a, 6]
        new.separation[a, 1] = found[a, 7]
        j = _inherit(old, j, b1, b2, new, a, count, warm_starting)
    return store, new


assert [name for k, name, _, _ in LAYOUT.blocks if k == 1][2] == "count"


@numba.njit(cache=True)
def flat_contact_count(store):
    """Contacts in a store: the sum of its `count` block (the third int block). A kernel: NumPy's
    slices and sum cost 2 us a call, which every step request and batch item paid twice."""
    _, ints, n = split_flat(store, FLOAT_WIDTH, WIDTH)
    total = 0
    for a in range(2 * n, 3 * n):
        total += ints[a]
    return total
