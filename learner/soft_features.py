"""The features of the `soft-step` learner, taken per substep before its contact solve, on the
isolated solve (docs/DESIGN.md, soft-step)."""
import functools
from dataclasses import dataclass, fields

import numba
import numpy as np

from engine.arbiters import Arbiters
from engine.options import WORK_FIELDS, SoftStepOptions
from engine.solvers import soft_step
from engine.solvers.soft_step import H, SLOP, contact_bias, plain_contact_passes
from engine.tolerance import tolerance
from learner.features import COMPRESSORS, FeatureSpec, extract_into, gravity_dt_vector, impulses

METHOD = "soft-step"
# The options a model's teacher depends on (and the position correction): a world whose
# soft-step options differ is out of the model's domain as a whole.
TEACHER_OPTIONS = tuple(f.name for f in fields(SoftStepOptions)
                        if f.name not in WORK_FIELDS | {"speculative_distance", "speed_margin", "sweep"})

ARBITER_EXTRA = ("mass_scale", "impulse_scale", "passes", "log10_soft_scale", "stack_depth")
SLOT_EXTRA = ("speculative", "soft_bias_imp", "iso_dn", "iso_dt", "iso_vn_imp")
N_BASE_ARBITER = 7    # features.py: arbiter block, then 14 per slot
N_BASE_SLOT = 14
SEPARATION, BIAS_IMP = 4, 13  # features.py slot columns replaced here
N_ARBITER_EXTRA, N_SLOT_EXTRA = len(ARBITER_EXTRA), len(SLOT_EXTRA)


@dataclass(frozen=True)
class SoftFeatureSpec:
    """The soft-step feature layout. `k_iterations` is box2d-lite's field, always 0 here (kept
    so a model directory reads like any other: learner/model.py parses it)."""

    neighbours: bool = True
    k_iterations: int = 0

    @property
    def base(self):
        return FeatureSpec(k_iterations=0, neighbours=self.neighbours)

    @property
    def key(self):
        return f"soft-nb{int(self.neighbours)}-v1"

    @property
    def names(self):
        return (self.base.names + list(ARBITER_EXTRA)
                + [f"{name}[{c}]" for c in range(2) for name in SLOT_EXTRA])

    @property
    def size(self):
        return self.base.size + len(ARBITER_EXTRA) + 2 * len(SLOT_EXTRA)

    def to_dict(self):
        return {"kind": METHOD, "k_iterations": 0, "neighbours": self.neighbours}

    @classmethod
    def from_dict(cls, data):
        if data.get("kind") != METHOD:
            raise ValueError("not a soft-step feature spec")
        return cls(neighbours=bool(data["neighbours"]))


def gravity_h(world):
    """|g| h: the tolerance's absolute term for impulses of one substep."""
    return float(np.hypot(world.gravity[0], world.gravity[1]) * world.method.h)


def stack_depth(body1, body2, inv_mass):
    """(A,) the tallest stack in each arbiter's island (soft_step.island_depths), as a feature.

    The gate needs it: a model knows columns only as tall as it was trained on, and defers
    taller ones.
    """
    return soft_step.island_depths(body1, body2, inv_mass).astype(np.float64)


def teacher_options(scene):
    """The soft-step options (defaults filled in) and position correction the teacher used."""
    options = scene.solver if isinstance(scene.solver, SoftStepOptions) else SoftStepOptions()
    out = {k: getattr(options, k) for k in TEACHER_OPTIONS}
    out["position_correction"] = bool(scene.position_correction)
    return out


def spec_of(model):
    return SoftFeatureSpec.from_dict(model.info["features"])


@numba.njit(cache=True)
def isolated_solve(arb, stage, bodies, use_bias, passes, block_solve, mask):
    """Each masked arbiter's soft solve of this substep alone, on private copies of its two bodies:
    ((A, 4) impulses, (A, 2) normal speeds it leaves). The world is not touched."""
    n = arb.body1.shape[0]
    own1 = np.empty(n, dtype=np.int64)
    own2 = np.empty(n, dtype=np.int64)
    pair_bodies = np.empty(2 * n, dtype=np.int64)
    for a in range(n):
        own1[a], own2[a] = 2 * a, 2 * a + 1
        pair_bodies[2 * a], pair_bodies[2 * a + 1] = arb.body1[a], arb.body2[a]
    private = Arbiters(own1, own2, arb.count, arb.friction, arb.normal, arb.position, arb.separation,
                       arb.feature, arb.pn.copy(), arb.pt.copy(), arb.pnb, arb.mass_n, arb.mass_t,
                       arb.bias, arb.r1, arb.r2)
    v = np.empty((2 * n, 2))
    w = np.empty(2 * n)
    im = np.empty(2 * n)
    ii = np.empty(2 * n)
    for i in range(2 * n):
        b = pair_bodies[i]
        v[i, 0], v[i, 1], w[i] = bodies.vel[b, 0], bodies.vel[b, 1], bodies.angvel[b]
        im[i], ii[i] = bodies.inv_mass[b], bodies.inv_inertia[b]
    plain_contact_passes(private, stage, v, w, im, ii, use_bias, passes, block_solve, mask)
    vn = np.empty((n, 2))
    for a in range(n):
        nx, ny = arb.normal[a, 0], arb.normal[a, 1]
        w1, w2 = w[2 * a], w[2 * a + 1]
        for c in range(2):
            dvx = (v[2 * a + 1, 0] - w2 * arb.r2[a, c, 1]) - (v[2 * a, 0] - w1 * arb.r1[a, c, 1])
            dvy = (v[2 * a + 1, 1] + w2 * arb.r2[a, c, 0]) - (v[2 * a, 1] + w1 * arb.r1[a, c, 0])
            vn[a, c] = dvx * nx + dvy * ny
    return impulses(private), vn


@numba.njit(cache=True)
def soft_features_kernel(arb, stage, bodies, use_bias, passes, block_solve, mask, feature_args):
    """(features, base prediction p_iso, scale, m_eff, isolated normal speeds vn_iso masked to the
    used slots) of every arbiter for this substep's solve; masked arbiters only are solved.
    `feature_args` as feature_args makes them (its stack depth is constant over a step)."""
    g_h, neighbours, rounds, mode, g_vec, n_base, depth = feature_args
    n = arb.body1.shape[0]
    pre = impulses(arb)
    p_iso, vn_iso = isolated_solve(arb, stage, bodies, use_bias, passes, block_solve, mask)
    n_features = n_base + N_ARBITER_EXTRA + 2 * N_SLOT_EXTRA
    features = np.zeros((n, n_features))
    ignored = np.empty(n)
    m_eff = np.empty(n)
    extract_into(arb, bodies, pre, p_iso, g_h, neighbours, rounds, mode, g_vec, features[:, :n_base], ignored, m_eff)
    scale = np.empty(n)
    h, slop = stage.params[H], stage.params[SLOP]
    for a in range(n):
        p2 = 0.0
        for j in range(4):
            p2 += p_iso[a, j] * p_iso[a, j]
        s = max(tolerance(np.sqrt(p2), m_eff[a], g_h), 1e-12)
        scale[a] = s
        o = n_base
        features[a, o] = stage.mass_scale[a]
        features[a, o + 1] = stage.impulse_scale[a]
        features[a, o + 2] = float(passes)
        features[a, o + 3] = np.log10(s)
        features[a, o + 4] = depth[a]
        deepest = stage.separation[a, 0]
        if arb.count[a] == 2:
            deepest = min(deepest, stage.separation[a, 1])
        for c in range(2):
            if c >= arb.count[a]:
                vn_iso[a, c] = 0.0
                continue
            sep = stage.separation[a, c]
            speculative = sep > 0.0
            # The biased pass's velocity target, as the kernel computes it (the island's push limit).
            bias = contact_bias(sep, deepest, use_bias, h, slop, stage.push[a], stage.bias_rate[a])
            m = arb.mass_n[a, c]
            b = N_BASE_ARBITER + N_BASE_SLOT * c
            features[a, b + SEPARATION] = sep
            bias_imp = np.arcsinh(bias * m / s)  # in the base block and in the soft-step one
            features[a, b + BIAS_IMP] = bias_imp
            o = n_base + N_ARBITER_EXTRA + N_SLOT_EXTRA * c
            features[a, o] = 1.0 if speculative else 0.0
            features[a, o + 1] = bias_imp
            features[a, o + 2] = np.arcsinh((p_iso[a, 2 * c] - pre[a, 2 * c]) / s)
            features[a, o + 3] = np.arcsinh((p_iso[a, 2 * c + 1] - pre[a, 2 * c + 1]) / s)
            features[a, o + 4] = np.arcsinh(vn_iso[a, c] * m / s)
    return features, p_iso, scale, m_eff, vn_iso


@functools.lru_cache(maxsize=None)
def _spec_args(spec):
    """(neighbours, rounds, compressor code, base size) of a spec (size lists every name)."""
    base = spec.base
    return base.neighbours, base.rounds, COMPRESSORS[base.compress], base.size


def feature_args(world, spec):
    """soft_features_kernel's `feature_args`, one tuple (stack depth: constant over a step)."""
    arb = world.arbiters
    neighbours, rounds, mode, n_base = _spec_args(spec)
    return (gravity_h(world), neighbours, rounds, mode, gravity_dt_vector(world), n_base,
            stack_depth(arb.body1, arb.body2, world.inv_mass))


def soft_features(world, spec, mask):
    """soft_features_kernel for a world in its current substep, from Python."""
    method = world.method
    return soft_features_kernel(world.arbiters, method.stage, world.bodies, method.use_bias, method.passes,
                                method.block_solve, mask, feature_args(world, spec))
