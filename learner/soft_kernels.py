"""The soft-step learned and hybrid steps: the method's whole substep loop with the contact solve
replaced, in one numba call per step, stage for stage as run_substeps (docs/DESIGN.md, soft-step)."""
import numba
import numpy as np

from engine.integrate import Bodies
from engine.solvers.soft_step import solve_contacts_kernel, substep_begin, substep_end
from engine.tolerance import tolerance
from learner.features import impulses
from learner.forward import forward_into, mean_prediction
from learner.gate import ACCEPTED, INADMISSIBLE, OUT_OF_DOMAIN, UNCERTAIN, decide_kernel
from learner.impulses import apply_impulses, touching_deferred
from learner.soft_features import N_ARBITER_EXTRA, N_SLOT_EXTRA, soft_features_kernel


@numba.njit(cache=True)
def approaching(arb, mask, tol, vel, angvel, vn_iso):
    """Masked arbiters with a contact approaching faster than the isolated soft solve leaves it by
    more than an impulse error of `tol` explains (tol / mass_n): the prediction pushed too little
    (soft contacts legitimately leave some approach, so the bound is the soft law's)."""
    n = arb.body1.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    for a in range(n):
        if not mask[a]:
            continue
        b1, b2 = arb.body1[a], arb.body2[a]
        w1, w2 = angvel[b1], angvel[b2]
        nx, ny = arb.normal[a, 0], arb.normal[a, 1]
        for c in range(arb.count[a]):
            dvx = (vel[b2, 0] - w2 * arb.r2[a, c, 1]) - (vel[b1, 0] - w1 * arb.r1[a, c, 1])
            dvy = (vel[b2, 1] + w2 * arb.r2[a, c, 0]) - (vel[b1, 1] + w1 * arb.r1[a, c, 0])
            vn = dvx * nx + dvy * ny
            if vn < vn_iso[a, c] - tol[a] / arb.mass_n[a, c]:
                out[a] = True
    return out


@numba.njit(cache=True)
def hybrid_solve(arb, stage, bodies, use_bias, passes, block_solve, awake, feature_args, model, gate):
    """The hybrid's contact solve of one substep; returns (features, pk, scale,
    m_eff, codes, accept, label). `gate` = (use_model, members, domain lo, domain hi, uncertainty
    threshold, velocity cap, defer neighbours)."""
    use_model, members, lo, hi, threshold, cap, defer_neighbours = gate
    g_h = feature_args[0]
    n = arb.body1.shape[0]
    features, pk, scale, m_eff, vn_iso = soft_features_kernel(arb, stage, bodies, use_bias, passes, block_solve,
                                                              awake, feature_args)
    codes = np.full(n, OUT_OF_DOMAIN, dtype=np.int64)  # when the model is not used
    accept = np.zeros(n, dtype=np.bool_)
    if use_model:
        out = np.zeros((members, n, 4))
        forward_into(features, model, members, out)
        codes, predicted, _ = decide_kernel(out, features, lo, hi, pk, scale, m_eff, arb.count,
                                             arb.friction, np.full(n, g_h), threshold, cap)
        any_accept = False
        for a in range(n):
            accept[a] = codes[a] == ACCEPTED and awake[a]
            any_accept |= accept[a]
        if defer_neighbours and any_accept:
            near = touching_deferred(arb, accept | ~awake, bodies.inv_mass)
            for a in range(n):
                if near[a] and accept[a]:
                    codes[a] = UNCERTAIN
                    accept[a] = False
        any_accept = accept.any()
        if any_accept:
            tol = np.empty(n)
            for a in range(n):
                p2 = 0.0
                for j in range(4):
                    p2 += predicted[a, j] * predicted[a, j]
                tol[a] = tolerance(np.sqrt(p2), m_eff[a], g_h)
            fallback = impulses(arb)
            apply_impulses(arb, accept, predicted, bodies)
            bad = approaching(arb, accept, tol, bodies.vel, bodies.angvel, vn_iso)
            if bad.any():
                # Back to the pre-solve impulses: the analytic solve takes them over.
                apply_impulses(arb, bad, fallback, bodies)
                for a in range(n):
                    if bad[a]:
                        codes[a] = INADMISSIBLE
                        accept[a] = False
    deferred = ~accept & awake
    solve_contacts_kernel(arb, stage, bodies, use_bias, passes, block_solve, deferred)
    return features, pk, scale, m_eff, codes, accept, impulses(arb)


@numba.njit(cache=True, nogil=True)
def hybrid_substeps(arb, jt, stage, pos, angle, vel, angvel, inv_mass, inv_inertia, gx, gy, substeps,
                    use_bias, passes, relax_passes, block_solve, body_awake, arbiter_awake, joint_awake,
                    feature_args, collect, model, gate):
    """run_substeps with the hybrid contact solve. Per substep (leading axis): codes and
    accept, and (collect, else no rows) features, pk, scale, m_eff and label (the impulses after
    the deferred solve); then tally[code]: the awake arbiters' codes over the step."""
    bodies = Bodies(pos, angle, vel, angvel, inv_mass, inv_inertia)
    n = arb.body1.shape[0]
    n_features = feature_args[5] + N_ARBITER_EXTRA + 2 * N_SLOT_EXTRA  # [5]: the base features' count
    rows = substeps if collect else 0
    all_features = np.empty((rows, n, n_features))
    all_pk = np.empty((rows, n, 4))
    all_label = np.empty((rows, n, 4))
    all_scale = np.empty((rows, n))
    all_m_eff = np.empty((rows, n))
    tally = np.zeros(4, dtype=np.int64)
    all_codes = np.empty((substeps, n), dtype=np.int64)
    all_accept = np.empty((substeps, n), dtype=np.bool_)
    for k in range(substeps):
        substep_begin(arb, jt, stage, bodies, gx, gy, use_bias, passes, body_awake, arbiter_awake, joint_awake)
        features, pk, scale, m_eff, codes, accept, label = hybrid_solve(
            arb, stage, bodies, use_bias, passes, block_solve, arbiter_awake, feature_args, model, gate)
        if collect:
            all_features[k] = features
            all_pk[k] = pk
            all_label[k] = label
            all_scale[k] = scale
            all_m_eff[k] = m_eff
        all_codes[k] = codes
        all_accept[k] = accept
        for a in range(n):
            if arbiter_awake[a]:
                tally[codes[a]] += 1
        substep_end(arb, jt, stage, bodies, relax_passes, block_solve, arbiter_awake, joint_awake)
    return all_features, all_pk, all_scale, all_m_eff, all_codes, all_accept, all_label, tally


@numba.njit(cache=True)
def learned_solve(arb, stage, bodies, use_bias, passes, block_solve, awake, feature_args, model, members):
    """The learned solve of one substep: the first `members` members' mean, clamped."""
    n = arb.body1.shape[0]
    features, pk, scale, _, _ = soft_features_kernel(arb, stage, bodies, use_bias, passes, block_solve, awake,
                                                     feature_args)
    out = np.zeros((members, n, 4))
    forward_into(features, model, members, out)
    predicted = mean_prediction(out, members, pk, scale, arb.count, arb.friction, awake)
    apply_impulses(arb, awake, predicted, bodies)


@numba.njit(cache=True, nogil=True)
def learned_substeps(arb, jt, stage, pos, angle, vel, angvel, inv_mass, inv_inertia, gx, gy, substeps,
                     use_bias, passes, relax_passes, block_solve, body_awake, arbiter_awake, joint_awake,
                     feature_args, model, members):
    """run_substeps with the learned contact solve (none when nothing is awake)."""
    bodies = Bodies(pos, angle, vel, angvel, inv_mass, inv_inertia)
    any_awake = arbiter_awake.any()
    for _ in range(substeps):
        substep_begin(arb, jt, stage, bodies, gx, gy, use_bias, passes, body_awake, arbiter_awake, joint_awake)
        if any_awake:
            learned_solve(arb, stage, bodies, use_bias, passes, block_solve, arbiter_awake, feature_args, model,
                          members)
        substep_end(arb, jt, stage, bodies, relax_passes, block_solve, arbiter_awake, joint_awake)
