"""Contact-frame features of every arbiter, computed for a whole step in one numba pass
(docs/DESIGN.md, the learned solve)."""
import functools
from dataclasses import asdict, dataclass

import numba
import numpy as np

from engine.tolerance import tolerance as tolerance_of

SLOT_NAMES = ("rn1", "rt1", "rn2", "rt2", "separation", "pk_n", "pk_t", "dpk_n", "dpk_t",
              "moved_n", "moved_t", "vn_imp", "vt_imp", "bias_imp")
ARBITER_NAMES = ("two_points", "friction", "im1", "im2", "ii1", "ii2", "log10_scale")
NEIGHBOUR_NAMES = ("nb1_p", "nb1_dp", "nb1_count", "nb2_p", "nb2_dp", "nb2_count")
ROUND2_NAMES = ("nb1_need_n", "nb1_need_t", "nb1_hop2", "nb2_need_n", "nb2_need_t", "nb2_hop2")
COMPRESSORS = {"asinh": 0, "sqrt": 1, "quarter": 2, "quarter32": 3}
# quarter32's largest 1 + |x| in float32 (beyond it the feature keeps growing, like x / 1.3e28,
# and stays far out of any training domain instead of overflowing to zero).
QUARTER32_CAP = 3e38


@numba.njit(cache=True, inline="always")
def _squash(x, mode):
    """The compressor: asinh (mode 0), x / sqrt(1 + |x|) (mode 1), x / (1 + |x|)^(3/4) (mode 2) or
    the same in float32 (mode 3, "quarter32")."""
    if mode == 0:
        return np.arcsinh(x)
    if mode == 1:
        return x / np.sqrt(1.0 + abs(x))
    if mode == 3:
        # quarter in float32: (1 + |x|)^(-3/4) from float32 square roots and division, times
        # x in float64 (relative error ~2e-7, under the float32 the buffer keeps features in).
        u = 1.0 + abs(x)
        r = np.sqrt(np.float32(QUARTER32_CAP if u > QUARTER32_CAP else u))  # NaN stays NaN
        return x * np.float64(np.float32(1.0) / (r * np.sqrt(r)))
    # Grows like |x|^(1/4): closer to asinh's log over the ratios' range (up to ~1e4) than
    # sqrt's |x|^(1/2), and still only square roots and a division (no libm call).
    r = np.sqrt(1.0 + abs(x))
    return x / (r * np.sqrt(r))


@dataclass(frozen=True)
class FeatureSpec:
    k_iterations: int = 2
    neighbours: bool = True
    rounds: int = 1  # rounds of contact-graph aggregation (2: balance and second-hop features)
    # How impulse ratios are compressed: "asinh" (log-like), "sqrt", x / sqrt(1 + |x|), "quarter",
    # x / (1 + |x|)^(3/4) (square roots only, grows like |x|^(1/4)), or "quarter32", quarter's
    # square roots and division in float32 (cheaper still).
    compress: str = "asinh"

    def __post_init__(self):
        if self.compress not in COMPRESSORS:
            raise ValueError(f"compress must be one of {sorted(COMPRESSORS)}, got {self.compress!r}")
        if self.rounds not in (1, 2):
            raise ValueError(f"rounds must be 1 or 2, got {self.rounds}")
        if self.rounds == 2 and not self.neighbours:
            raise ValueError("rounds = 2 needs the neighbour features")

    @functools.cached_property
    def key(self):
        """Identifies features that are comparable: the buffer only mixes cases of one key."""
        rounds = "" if self.rounds == 1 else f"r{self.rounds}"
        compress = "" if self.compress == "asinh" else f"-{self.compress}"
        return f"k{self.k_iterations}-nb{int(self.neighbours)}{rounds}{compress}-v1"

    @property
    def names(self):
        slots = [f"{name}[{c}]" for c in range(2) for name in SLOT_NAMES]
        return (list(ARBITER_NAMES) + slots + (list(NEIGHBOUR_NAMES) if self.neighbours else [])
                + (list(ROUND2_NAMES) if self.rounds == 2 else []))

    @functools.cached_property
    def size(self):
        # Cached: the kernels take it every step, and building the names is slow.
        return len(self.names)

    def to_dict(self):
        return asdict(self)

    @classmethod
    def from_dict(cls, data):
        return cls(k_iterations=int(data["k_iterations"]), neighbours=bool(data["neighbours"]),
                   rounds=int(data.get("rounds", 1)), compress=str(data.get("compress", "asinh")))


@numba.njit(cache=True)
def impulses(arb):
    """(A, 4) accumulated impulses [Pn0, Pt0, Pn1, Pt1]; unused slots are zero."""
    n = arb.pn.shape[0]
    out = np.empty((n, 4))
    for a in range(n):
        out[a, 0] = arb.pn[a, 0]
        out[a, 1] = arb.pt[a, 0]
        out[a, 2] = arb.pn[a, 1]
        out[a, 3] = arb.pt[a, 1]
    return out


def tolerance(p, m_eff, g_dt):
    """METRICS.md §1 tolerance per arbiter for impulses p (N, 4)."""
    return tolerance_of(np.sqrt((p * p).sum(axis=1)), m_eff, g_dt)


def gravity_dt(world):
    return float(np.hypot(world.gravity[0], world.gravity[1]) * world.dt)


def gravity_dt_vector(world):
    """(2,) gravity times the time step: the velocity a free body gains per step."""
    return np.ascontiguousarray(np.asarray(world.gravity, dtype=np.float64) * world.dt)


def feature_args(world, spec):
    """The feature kernels' arguments for a world and spec, as one tuple."""
    return (spec.k_iterations, gravity_dt(world), spec.neighbours, spec.rounds, COMPRESSORS[spec.compress],
            gravity_dt_vector(world), spec.size)


class FeatureArgs:
    """feature_args, built again only when the spec, gravity or dt changes (a per-step rebuild
    costs about as much as a small scene's pre-step). Read and replaced as one tuple, so a
    solver stepped from two threads never pairs one world's key with another's value."""

    def __init__(self):
        self._cached = (None, None, None)

    def get(self, world, spec):
        key = (float(world.gravity[0]), float(world.gravity[1]), world.dt)
        cached_spec, cached_key, value = self._cached
        if spec is not cached_spec or key != cached_key:
            value = feature_args(world, spec)
            self._cached = (spec, key, value)
        return value


# The compressed quantities of an arbiter, rows of extract_into's scratch array (the division by the
# tolerance scale and the compressor run over each row at once, vectorised, then are scattered
# to the feature columns): 9 per contact slot, 2 per side for the neighbours, 3 per side for round 2.
N_SQUASHED_SLOT = 9
N_SQUASHED = 2 * N_SQUASHED_SLOT + 4 + 6


@numba.njit(cache=True, error_model="numpy")
def _squash_rows(raw, rows, scale, mode):
    """raw[k, a] = _squash(raw[k, a] / scale[a], mode) for k < rows, one loop per compressor.

    Each loop calls _squash with its mode as a constant, so the compiler drops the other modes'
    branches and can vectorise over the arbiters (contiguous per row); the numpy error model
    drops the zero-division branch (scale > 0) that kept the loops scalar. Square roots and
    divisions are correctly rounded in vector registers too, so the results are the scalar
    ones bit for bit. Mode 3 multiplies by 1 / scale (one division per arbiter): the same bits
    as _squash(raw[k, a] * (1 / scale[a]), 3).
    """
    n = scale.shape[0]
    inv = 1.0 / scale
    for k in range(rows):
        row = raw[k]
        if mode == 0:
            for a in range(n):
                row[a] = _squash(row[a] / scale[a], 0)
        elif mode == 1:
            for a in range(n):
                row[a] = _squash(row[a] / scale[a], 1)
        elif mode == 2:
            for a in range(n):
                row[a] = _squash(row[a] / scale[a], 2)
        else:
            for a in range(n):
                row[a] = _squash(row[a] * inv[a], 3)


@numba.njit(cache=True)
def extract_into(arb, bodies, warm, previous, g_dt, neighbours, rounds, mode, g_vec, out, scale, m_eff):
    vel, angvel, inv_mass, inv_inertia = bodies.vel, bodies.angvel, bodies.inv_mass, bodies.inv_inertia
    n_arb = arb.body1.shape[0]
    n_arb_feats = 7
    # Per body: sum of |P| and |dP| over its arbiters, and their number (for the neighbours).
    body_p = np.zeros(inv_mass.shape[0])
    body_dp = np.zeros(inv_mass.shape[0])
    body_n = np.zeros(inv_mass.shape[0])
    own_p = np.empty(n_arb)
    own_dp = np.empty(n_arb)
    # The quantities to compress, before their division by the scale (zero where a slot or side
    # has none: 0 / s compresses to 0, which the feature columns hold there).
    raw = np.zeros((N_SQUASHED, n_arb))
    for a in range(n_arb):
        b1, b2 = np.uint64(arb.body1[a]), np.uint64(arb.body2[a])
        im1, im2 = inv_mass[b1], inv_mass[b2]
        m_eff[a] = 1.0 / (im1 + im2)
        p2 = 0.0
        dp2 = 0.0
        for c in range(arb.count[a]):
            pn, pt = arb.pn[a, c], arb.pt[a, c]
            p2 += pn * pn + pt * pt
            dn = pn - previous[a, 2 * c]
            dt = pt - previous[a, 2 * c + 1]
            dp2 += dn * dn + dt * dt
        s = tolerance_of(np.sqrt(p2), m_eff[a], g_dt)
        if s <= 0.0:
            s = 1e-12
        scale[a] = s
        own_p[a] = np.sqrt(p2)
        own_dp[a] = np.sqrt(dp2)
        for b in (b1, b2):
            body_p[b] += own_p[a]
            body_dp[b] += own_dp[a]
            body_n[b] += 1.0

        out[a, 0] = 1.0 if arb.count[a] == 2 else 0.0
        out[a, 1] = arb.friction[a]
        # Inverse masses relative to the pair's effective mass: dimensionless, sum to one.
        out[a, 2] = im1 * m_eff[a]
        out[a, 3] = im2 * m_eff[a]
        out[a, 4] = inv_inertia[b1] * m_eff[a]
        out[a, 5] = inv_inertia[b2] * m_eff[a]
        out[a, 6] = np.log10(s)

        nx, ny = arb.normal[a, 0], arb.normal[a, 1]
        tx, ty = ny, -nx
        for c in range(arb.count[a]):
            o = n_arb_feats + 14 * c
            q = N_SQUASHED_SLOT * c
            r1x, r1y = arb.r1[a, c, 0], arb.r1[a, c, 1]
            r2x, r2y = arb.r2[a, c, 0], arb.r2[a, c, 1]
            out[a, o + 0] = r1x * nx + r1y * ny
            out[a, o + 1] = r1x * tx + r1y * ty
            out[a, o + 2] = r2x * nx + r2y * ny
            out[a, o + 3] = r2x * tx + r2y * ty
            out[a, o + 4] = arb.separation[a, c]
            pn, pt = arb.pn[a, c], arb.pt[a, c]
            raw[q + 0, a] = pn
            raw[q + 1, a] = pt
            raw[q + 2, a] = pn - previous[a, 2 * c]
            raw[q + 3, a] = pt - previous[a, 2 * c + 1]
            raw[q + 4, a] = pn - warm[a, 2 * c]
            raw[q + 5, a] = pt - warm[a, 2 * c + 1]
            # Relative velocity at the contact after the cheap iterations, as the impulse that
            # would cancel it, in tolerances.
            dvx = vel[b2, 0] - angvel[b2] * r2y - vel[b1, 0] + angvel[b1] * r1y
            dvy = vel[b2, 1] + angvel[b2] * r2x - vel[b1, 1] - angvel[b1] * r1x
            vn = dvx * nx + dvy * ny
            vt = dvx * tx + dvy * ty
            raw[q + 6, a] = vn * arb.mass_n[a, c]
            raw[q + 7, a] = vt * arb.mass_t[a, c]
            raw[q + 8, a] = arb.bias[a, c] * arb.mass_n[a, c]

    rows = 2 * N_SQUASHED_SLOT
    if neighbours:
        q = rows
        o = n_arb_feats + 28
        for a in range(n_arb):
            for side in range(2):
                b = np.uint64(arb.body1[a] if side == 0 else arb.body2[a])
                # A static body (the ground) touches everything: its neighbours say nothing.
                if inv_mass[b] == 0.0:
                    continue
                raw[q + 2 * side + 0, a] = body_p[b] - own_p[a]
                raw[q + 2 * side + 1, a] = body_dp[b] - own_dp[a]
                out[a, o + 3 * side + 2] = body_n[b] - 1.0
        rows += 4
        if rounds == 2:
            _second_round(arb, inv_mass, g_vec, own_p, body_p, rows, raw)
            rows += 6

    _squash_rows(raw, rows, scale, mode)
    for a in range(n_arb):
        for c in range(arb.count[a]):
            o = n_arb_feats + 14 * c + 5
            q = N_SQUASHED_SLOT * c
            for i in range(N_SQUASHED_SLOT):
                out[a, o + i] = raw[q + i, a]
    if neighbours:
        q = 2 * N_SQUASHED_SLOT
        o = n_arb_feats + 28
        for a in range(n_arb):
            for side in range(2):
                out[a, o + 3 * side + 0] = raw[q + 2 * side + 0, a]
                out[a, o + 3 * side + 1] = raw[q + 2 * side + 1, a]
        if rounds == 2:
            q += 4
            o += 6
            for a in range(n_arb):
                for i in range(6):
                    out[a, o + i] = raw[q + i, a]


@numba.njit(cache=True)
def _second_round(arb, inv_mass, g_vec, own_p, body_p, q, raw):
    """The round-2 features (ROUND2_NAMES), before their division by the scale and compression,
    into raw[q:q + 6] (one row per feature, as extract_into's scratch array)."""
    n_arb = arb.body1.shape[0]
    n_bodies = inv_mass.shape[0]
    # Per body: the weight over the step plus every contact's impulse on it (a vector), and the
    # sum over its arbiters of what the body on their other side carries besides them.
    push = np.zeros((n_bodies, 2))
    hop = np.zeros(n_bodies)
    for b in range(n_bodies):
        if inv_mass[b] != 0.0:
            push[b, 0] = g_vec[0] / inv_mass[b]
            push[b, 1] = g_vec[1] / inv_mass[b]
    own = np.empty((n_arb, 2))
    for a in range(n_arb):
        nx, ny = arb.normal[a, 0], arb.normal[a, 1]
        pn = 0.0
        pt = 0.0
        for c in range(arb.count[a]):
            pn += arb.pn[a, c]
            pt += arb.pt[a, c]
        # The arbiter pushes body2 by P and body1 by -P (tangent t = (n.y, -n.x)).
        own[a, 0] = pn * nx + pt * ny
        own[a, 1] = pn * ny - pt * nx
        b1, b2 = arb.body1[a], arb.body2[a]
        push[b1, 0] -= own[a, 0]
        push[b1, 1] -= own[a, 1]
        push[b2, 0] += own[a, 0]
        push[b2, 1] += own[a, 1]
        if inv_mass[b2] != 0.0:
            hop[b1] += body_p[b2] - own_p[a]
        if inv_mass[b1] != 0.0:
            hop[b2] += body_p[b1] - own_p[a]
    for a in range(n_arb):
        nx, ny = arb.normal[a, 0], arb.normal[a, 1]
        b1, b2 = arb.body1[a], arb.body2[a]
        for side in range(2):
            b = b1 if side == 0 else b2
            other = b2 if side == 0 else b1
            if inv_mass[b] == 0.0:
                continue
            # What body b gets from everything but this arbiter; the arbiter's impulse on b
            # that would cancel it (on body1 the arbiter acts with -P, on body2 with +P).
            sign = 1.0 if side == 0 else -1.0
            sign_own = -1.0 if side == 0 else 1.0
            rest_x = push[b, 0] - sign_own * own[a, 0]
            rest_y = push[b, 1] - sign_own * own[a, 1]
            need_x = sign * rest_x
            need_y = sign * rest_y
            raw[q + 3 * side + 0, a] = need_x * nx + need_y * ny
            raw[q + 3 * side + 1, a] = need_x * ny - need_y * nx
            h = hop[b]
            if inv_mass[other] != 0.0:
                h -= body_p[other] - own_p[a]
            raw[q + 3 * side + 2, a] = h
