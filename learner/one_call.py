"""The learned and hybrid box2d-lite steps as one numba call each (no sleeping).

The separate calls (World.collide, the pre-step, the fused kernel, the hybrid's apply and
penetration checks, the deferred passes, integrate) each pay numba's dispatch, mostly for
unboxing the 16-array arbiter namedtuple and boxing new stores; on a small scene that costs
more than the arithmetic. Here the engine's collide phase (engine/solvers/whole_step.py) and
the solvers' own kernels (learner/fused.py, learner/impulses.py, the engine's passes) run in
the same order inside one kernel, so the results are bit for bit those of the separate calls;
only the dispatch goes. Each kernel takes the step's inputs as the flat tuple that
Box2DLiteMethod.step_inputs makes (whole_step.unpack). What is left in Python is the
statistics and, for the hybrid, the deferred cases for the buffer (only when something was
deferred).

The warm-start step takes two calls around the NumPy ensemble (gate.predict_mean, whose
batched products the kernels' per-member loops match only to rounding): collide phase, K passes
and features; then the predictions applied, the further passes and integrate.
"""
import numba
import numpy as np

from engine.arbiters import from_flat
from engine.integrate import integrate_velocities
from engine.solvers.adaptive import masked_passes
from engine.solvers.box2d_lite import iterate
from engine.solvers.whole_step import collide_inputs, unpack
from learner.features import ABS_TOL, COMPRESSORS, REL_TOL, _extract, gravity_dt, gravity_dt_vector, impulses
from learner.fused import _cheap_iterations, _hybrid_kernel, _learned_kernel
from learner.gate import ACCEPTED, INADMISSIBLE, UNCERTAIN
from learner.impulses import apply_impulses, penetrating, touching_deferred


def model_args(world, spec, packed, g_dt=None):
    """The feature spec's and packed model's arguments of the fused kernels, as one tuple (the
    spec's alone, feature_args, when packed is None)."""
    g_dt = gravity_dt(world) if g_dt is None else g_dt
    features = (spec.k_iterations, g_dt, spec.neighbours, spec.rounds, COMPRESSORS[spec.compress],
                gravity_dt_vector(world), spec.size)
    if packed is None:
        return features
    return features + (packed.layers, packed.layer_biases, packed.activation, packed.width)


class ModelArgs:
    """model_args and gravity_dt, built again only when the model, gravity or dt changes (a
    per-step rebuild costs about as much as the collide phase's pre-step on a small scene)."""

    def __init__(self):
        # (packed, spec, (gx, gy, dt), value) in one attribute: read and replaced whole, so a
        # solver stepped from two threads never pairs one world's key with another's value.
        self._cached = (None, None, None, None)

    def get(self, world, spec, packed):
        """(model_args tuple, g_dt) for this world and model."""
        key = (float(world.gravity[0]), float(world.gravity[1]), world.dt)
        cached_packed, cached_spec, cached_key, value = self._cached
        if packed is not cached_packed or spec is not cached_spec or key != cached_key:
            g_dt = gravity_dt(world)
            value = model_args(world, spec, packed, g_dt), g_dt
            self._cached = (packed, spec, key, value)
        return value


@numba.njit(cache=True)
def learned_step(t, iterations, model_args, members):
    """LearnedSolver.solve between the collide phase and integrate (`model_args` as model_args
    gives them). Returns the arbiters flat (fl, it) and their contact count."""
    s = unpack(t)
    fl, it = collide_inputs(s)
    arb = from_flat(fl, it)
    n = arb.body1.shape[0]
    joint_awake = np.ones(s.joints.body1.shape[0], np.bool_)
    remaining = iterations
    k, g_dt, neighbours, rounds, mode, g_vec, n_features, layers, layer_biases, activation, width = model_args
    if n:
        _learned_kernel(arb, s.joints, s.vel, s.angvel, s.inv_mass, s.inv_inertia, k, s.accumulate_impulses,
                        np.ones(n, np.bool_), joint_awake, g_dt, neighbours, rounds, mode, g_vec, n_features,
                        layers, layer_biases, activation, members, width)
        remaining = max(iterations - k, 0)
    if s.joints.body1.shape[0]:
        # Joints only: no arbiter is in the mask.
        iterate(arb, s.joints, s.vel, s.angvel, s.inv_mass, s.inv_inertia, remaining, s.accumulate_impulses,
                np.zeros(n, np.bool_), joint_awake)
    integrate_velocities(s.pos, s.angle, s.vel, s.angvel, s.dt)
    return fl, it, arb.count.sum()


@numba.njit(cache=True)
def _tolerance(p, m_eff, g_dt):
    # features.tolerance, summed in NumPy's order for a row of four (tested equal).
    out = np.empty(p.shape[0])
    for a in range(p.shape[0]):
        s = p[a, 0] * p[a, 0] + p[a, 1] * p[a, 1] + p[a, 2] * p[a, 2] + p[a, 3] * p[a, 3]
        out[a] = REL_TOL * np.sqrt(s) + ABS_TOL * m_eff[a] * g_dt
    return out


@numba.njit(cache=True)
def hybrid_step(t, iterations, model_args, members, lo, hi, threshold, cap, defer_neighbours, n_codes, adaptive):
    """HybridSolver.solve's modelled path between the collide phase and integrate (`adaptive`:
    the deferred passes' masked_passes argument).

    Returns (fl, it, contact count, solved, codes, accepted count, per-code tally, features,
    scale, m_eff, pk, impulses after the deferred passes, count, friction, arbiters frozen);
    the arbiters' count and friction are what the buffer's cases need, without the namedtuple
    of views. `solved` False (no arbiters): only the collide phase ran, and the caller finishes
    the step.
    """
    s = unpack(t)
    fl, it = collide_inputs(s)
    arb = from_flat(fl, it)
    n = arb.body1.shape[0]
    if n == 0:
        z = np.zeros((0, 4))
        return (fl, it, 0, False, np.zeros(0, np.int64), 0, np.zeros(n_codes, np.int64), np.zeros((0, 1)),
                np.zeros(0), np.zeros(0), z, z, arb.count, arb.friction, 0)
    joint_awake = np.ones(s.joints.body1.shape[0], np.bool_)
    k, g_dt, neighbours, rounds, mode, g_vec, n_features, layers, layer_biases, activation, width = model_args
    features, scale, m_eff, pk, codes, predicted = _hybrid_kernel(
        arb, s.joints, s.vel, s.angvel, s.inv_mass, s.inv_inertia, k, s.accumulate_impulses, np.ones(n, np.bool_),
        joint_awake, g_dt, neighbours, rounds, mode, g_vec, n_features, layers, layer_biases, activation, members,
        width, lo, hi, threshold, cap)
    accept = codes == ACCEPTED
    if defer_neighbours and accept.any():
        near = touching_deferred(arb, accept, s.inv_mass)
        for a in range(n):
            if near[a]:
                codes[a] = UNCERTAIN
                accept[a] = False
    tol = _tolerance(predicted, m_eff, g_dt)
    # solvers.apply_accepted: accepted predictions in, any left penetrating back out.
    if accept.any():
        apply_impulses(arb, accept, predicted, s.vel, s.angvel, s.inv_mass, s.inv_inertia)
        bad = penetrating(arb, accept, tol, s.vel, s.angvel)
        if bad.any():
            apply_impulses(arb, bad, pk, s.vel, s.angvel, s.inv_mass, s.inv_inertia)
            for a in range(n):
                if bad[a]:
                    codes[a] = INADMISSIBLE
                    accept[a] = False
    # The analytic passes the model's K left to do, for the deferred arbiters only.
    _, frozen = masked_passes(arb, s.joints, s.vel, s.angvel, s.inv_mass, s.inv_inertia,
                              iterations - min(k, iterations), s.accumulate_impulses, ~accept, joint_awake, adaptive)
    label = impulses(arb)
    integrate_velocities(s.pos, s.angle, s.vel, s.angvel, s.dt)
    tally = np.zeros(n_codes, np.int64)
    for a in range(n):
        tally[codes[a]] += 1
    return (fl, it, arb.count.sum(), True, codes, int(accept.sum()), tally, features, scale, m_eff, pk, label,
            arb.count, arb.friction, frozen)


@numba.njit(cache=True)
def warm_start_features(t, feature_args):
    """WarmStartSolver.solve's first half after the collide phase: the K cheap passes and the
    features (`feature_args`: model_args without a packed model). Returns (fl, it, features,
    scale, impulses after the passes, count, friction)."""
    s = unpack(t)
    fl, it = collide_inputs(s)
    arb = from_flat(fl, it)
    n = arb.body1.shape[0]
    k, g_dt, neighbours, rounds, mode, g_vec, n_features = feature_args
    features = np.zeros((n, n_features))
    scale = np.empty(n)
    m_eff = np.empty(n)
    if n:
        warm, previous = _cheap_iterations(arb, s.joints, s.vel, s.angvel, s.inv_mass, s.inv_inertia, k,
                                           s.accumulate_impulses, np.ones(n, np.bool_),
                                           np.ones(s.joints.body1.shape[0], np.bool_))
        _extract(arb, s.vel, s.angvel, s.inv_mass, s.inv_inertia, warm, previous, g_dt, neighbours, rounds, mode,
                 g_vec, features, scale, m_eff)
    return fl, it, features, scale, impulses(arb), arb.count, arb.friction


@numba.njit(cache=True)
def warm_start_finish(t, fl, it, predicted, iterations):
    """The second half: the predictions (A, 4) applied, `iterations` passes over every arbiter
    and joint, integrate."""
    s = unpack(t)
    arb = from_flat(fl, it)
    n = arb.body1.shape[0]
    awake = np.ones(n, np.bool_)
    if n:
        apply_impulses(arb, awake, predicted, s.vel, s.angvel, s.inv_mass, s.inv_inertia)
    iterate(arb, s.joints, s.vel, s.angvel, s.inv_mass, s.inv_inertia, iterations, s.accumulate_impulses, awake,
            np.ones(s.joints.body1.shape[0], np.bool_))
    integrate_velocities(s.pos, s.angle, s.vel, s.angvel, s.dt)
