"""The soft-step learned and hybrid steps in one numba call per step (all substeps).

learner/soft_step.py's solvers run once per substep in Python: a dozen NumPy calls for the
features, the ensemble, the gate, apply / rollback and the deferred solve, plus the seven
engine kernels of each substep (engine/solvers/soft_step.py's _substep_loop). Their dispatch
overhead is 25-80x the analytic step. Here run_substeps' loop runs inside one kernel with the
contact solve replaced by the learned or hybrid solve of soft_step.py, stage for stage:

    isolated solve -> features (features._extract + the soft-step columns) -> ensemble
    (fused._forward) -> gate (gate._decide_kernel, touching_deferred) -> apply, rollback of
    approaching ones -> analytic solve of the deferred.

The arithmetic is soft_step.py's; only numba's libm (tanh, asinh, log10) differs from NumPy's
SIMD loops by an ulp here and there (tests/test_soft_fused.py bounds the difference). The
hybrid kernel returns every substep's features, base predictions, labels and codes so the
deferred cases go to the buffer in one batch per step.

As for learner/fused.py, numba's on-disk cache keys these kernels on this file only: after a
change to what they call (features._extract, the engine's soft-step kernels) touch this file or
clear learner/__pycache__ (touched for features._extract's vectorised compressor and the
quarter32 mode, notes section 12).
"""
import numba
import numpy as np

from engine.arbiters import Arbiters
from engine.solvers.soft_step import (H, MAX_PUSH, SLOP, plain_contact_passes, solve_contacts_kernel,
                                      substep_begin, substep_end)
from learner.features import ABS_TOL, REL_TOL, _extract, impulses
from learner.fused import TANH, _activate
from learner.gate import ACCEPTED, INADMISSIBLE, UNCERTAIN, _decide_kernel
from learner.impulses import apply_impulses, touching_deferred

N_BASE_ARBITER, N_BASE_SLOT = 7, 14  # soft_step.py's layout constants
SEPARATION, BIAS_IMP = 4, 13
N_ARBITER_EXTRA, N_SLOT_EXTRA = 5, 5


# exp(-2|x|) = 2^-k exp(r): Cody-Waite reduction by ln 2 (split in a high and a low part).
LN2_HI = 6.93147180369123816490e-01
LN2_LO = 1.90821492927058770002e-10
TWO_OVER_LN2 = 2.88539008177792681472e+00
# exp(r) for |r| <= ln2 / 2: Taylor terms 1 / n! up to n = 12 (error below 1e-17).
EXP_TERMS = (1.0 / 479001600.0, 1.0 / 39916800.0, 1.0 / 3628800.0, 1.0 / 362880.0, 1.0 / 40320.0,
             1.0 / 5040.0, 1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0)


@numba.njit(cache=True, error_model="numpy")
def tanh_inplace(x, bits):
    """x[:] = tanh(x) (1-d), within 2.3e-16 of NumPy's. numba calls libm's tanh per element
    (~16 ns; NumPy's SIMD loop, which the per-substep path used, ~1.4 ns): here two loops
    without calls, which LLVM vectorises (~2 ns), the second reading 2^-k from `bits` (int64,
    as long as x) as float64. |x| >= 20 gives +-1 (tanh(20) rounds to 1)."""
    n = x.shape[0]
    for i in range(n):
        a = np.minimum(np.abs(x[i]), 20.0)
        k = np.floor(a * TWO_OVER_LN2 + 0.5)
        r = (-2.0 * a + k * LN2_HI) + k * LN2_LO
        p = EXP_TERMS[0]
        for term in EXP_TERMS[1:]:
            p = p * r + term
        bits[i] = (np.int64(1023) - np.int64(k)) << 52  # the float64 bits of 2^-k
        # x itself is still needed for the sign: keep exp(r) in a second pass's input
        x[i] = np.copysign(p, x[i]) if x[i] == x[i] else x[i]
    scale = bits.view(np.float64)
    for i in range(n):
        p = x[i]
        e = np.abs(p) * scale[i]
        t = (1.0 - e) / (1.0 + e)
        x[i] = -t if p < 0.0 else (t if p == p else p)  # NaN stays NaN


@numba.njit(cache=True)
def _forward(features, x_mean, x_inv_std, weights, biases, activation, members, out):
    """fused._forward's math (one BLAS product per layer and member) with the bias added in
    place and tanh from tanh_inplace: out[m] = member m's outputs (N, 4) for m < members."""
    x = (features - x_mean) * x_inv_std
    n_layers = len(weights)
    bits = np.empty(x.shape[0] * max(x.shape[1], 64), dtype=np.int64)
    for m in range(members):
        h = x
        for layer in range(n_layers):
            z = np.dot(h, weights[layer][m])
            b = biases[layer][m]
            for i in range(z.shape[0]):
                for j in range(z.shape[1]):
                    z[i, j] += b[j]
            if layer == n_layers - 1:
                out[m] = z
            elif activation == TANH:
                flat = z.reshape(z.size)
                if bits.shape[0] < flat.shape[0]:
                    bits = np.empty(flat.shape[0], dtype=np.int64)
                tanh_inplace(flat, bits[:flat.shape[0]])
                h = z
            else:
                h = _activate(z, activation)


@numba.njit(cache=True)
def _isolated(arb, stage, vel, angvel, inv_mass, inv_inertia, use_bias, passes, block_solve, mask):
    """soft_step.isolated_solve: ((A, 4) impulses, (A, 2) normal speeds left), on body copies."""
    n = arb.body1.shape[0]
    own1 = np.empty(n, dtype=np.int64)
    own2 = np.empty(n, dtype=np.int64)
    bodies = np.empty(2 * n, dtype=np.int64)
    for a in range(n):
        own1[a], own2[a] = 2 * a, 2 * a + 1
        bodies[2 * a], bodies[2 * a + 1] = arb.body1[a], arb.body2[a]
    private = Arbiters(own1, own2, arb.count, arb.friction, arb.normal, arb.position, arb.separation,
                       arb.feature, arb.pn.copy(), arb.pt.copy(), arb.pnb, arb.mass_n, arb.mass_t,
                       arb.bias, arb.r1, arb.r2)
    v = np.empty((2 * n, 2))
    w = np.empty(2 * n)
    im = np.empty(2 * n)
    ii = np.empty(2 * n)
    for i in range(2 * n):
        b = bodies[i]
        v[i, 0], v[i, 1], w[i] = vel[b, 0], vel[b, 1], angvel[b]
        im[i], ii[i] = inv_mass[b], inv_inertia[b]
    plain_contact_passes(private, stage, v, w, im, ii, use_bias, passes, block_solve, mask)
    vn = np.empty((n, 2))
    for a in range(n):
        nx, ny = arb.normal[a, 0], arb.normal[a, 1]
        w1, w2 = w[2 * a], w[2 * a + 1]
        for c in range(2):
            # soft_step.normal_speeds' expression order, slot by slot.
            dvx = (v[2 * a + 1, 0] - w2 * arb.r2[a, c, 1]) - (v[2 * a, 0] - w1 * arb.r1[a, c, 1])
            dvy = (v[2 * a + 1, 1] + w2 * arb.r2[a, c, 0]) - (v[2 * a, 1] + w1 * arb.r1[a, c, 0])
            vn[a, c] = dvx * nx + dvy * ny
    return impulses(private), vn


@numba.njit(cache=True)
def soft_features_kernel(arb, stage, vel, angvel, inv_mass, inv_inertia, use_bias, passes, block_solve,
                         mask, g_h, neighbours, rounds, mode, g_vec, n_base, depth):
    """soft_step.soft_features in one call: (features, p_iso, scale, m_eff, vn_iso masked to the
    used slots). `depth` is soft_step.stack_depth, constant over a step."""
    n = arb.body1.shape[0]
    pre = impulses(arb)
    p_iso, vn_iso = _isolated(arb, stage, vel, angvel, inv_mass, inv_inertia, use_bias, passes,
                              block_solve, mask)
    n_features = n_base + N_ARBITER_EXTRA + 2 * N_SLOT_EXTRA
    features = np.zeros((n, n_features))
    ignored = np.empty(n)
    m_eff = np.empty(n)
    _extract(arb, vel, angvel, inv_mass, inv_inertia, pre, p_iso, g_h, neighbours, rounds, mode, g_vec,
             features[:, :n_base], ignored, m_eff)
    scale = np.empty(n)
    h, slop, max_push = stage.params[H], stage.params[SLOP], stage.params[MAX_PUSH]
    for a in range(n):
        p2 = 0.0
        for j in range(4):
            p2 += p_iso[a, j] * p_iso[a, j]
        s = max(REL_TOL * np.sqrt(p2) + ABS_TOL * m_eff[a] * g_h, 1e-12)
        scale[a] = s
        o = n_base
        features[a, o] = stage.mass_scale[a]
        features[a, o + 1] = stage.impulse_scale[a]
        features[a, o + 2] = float(passes)
        features[a, o + 3] = np.log10(s)
        features[a, o + 4] = depth[a]
        for c in range(2):
            if c >= arb.count[a]:
                vn_iso[a, c] = 0.0
                continue
            sep = stage.separation[a, c]
            speculative = sep > 0.0
            # soft_step.soft_bias: speculative s / h, else the soft push-out (none without bias).
            if speculative:
                bias = sep / h
            elif use_bias:
                bias = max(stage.bias_rate[a] * min(0.0, sep + slop), -max_push)
            else:
                bias = 0.0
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


@numba.njit(cache=True)
def _approaching(arb, mask, tol, vel, angvel, vn_iso):
    """soft_step.approaching: accepted arbiters a contact of which approaches faster than the
    isolated solve leaves it by more than tol / mass_n."""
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
def _hybrid_solve(arb, stage, vel, angvel, inv_mass, inv_inertia, use_bias, passes, block_solve, awake,
                  g_h, neighbours, rounds, mode, g_vec, n_base, depth, use_model, x_mean, x_inv_std,
                  weights, biases, activation, members, width, lo, hi, threshold, cap, defer_neighbours):
    """SoftStepHybridSolver.solve's arithmetic for one substep; returns (features, pk, scale,
    m_eff, codes, accept, label)."""
    n = arb.body1.shape[0]
    features, pk, scale, m_eff, vn_iso = soft_features_kernel(
        arb, stage, vel, angvel, inv_mass, inv_inertia, use_bias, passes, block_solve, awake, g_h,
        neighbours, rounds, mode, g_vec, n_base, depth)
    codes = np.full(n, 1, dtype=np.int64)  # gate.OUT_OF_DOMAIN when the model is not used
    accept = np.zeros(n, dtype=np.bool_)
    if use_model:
        out = np.zeros((members, n, 4))
        _forward(features, x_mean, x_inv_std, weights, biases, activation, members, out)
        codes, predicted, _ = _decide_kernel(out, features, lo, hi, pk, scale, m_eff, arb.count,
                                             arb.friction, np.full(n, g_h), threshold, cap)
        any_accept = False
        for a in range(n):
            accept[a] = codes[a] == ACCEPTED and awake[a]
            any_accept |= accept[a]
        if defer_neighbours and any_accept:
            near = touching_deferred(arb, accept | ~awake, inv_mass)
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
                tol[a] = REL_TOL * np.sqrt(p2) + ABS_TOL * m_eff[a] * g_h
            fallback = impulses(arb)
            apply_impulses(arb, accept, predicted, vel, angvel, inv_mass, inv_inertia)
            bad = _approaching(arb, accept, tol, vel, angvel, vn_iso)
            if bad.any():
                # Back to the pre-solve impulses: the analytic solve takes them over.
                apply_impulses(arb, bad, fallback, vel, angvel, inv_mass, inv_inertia)
                for a in range(n):
                    if bad[a]:
                        codes[a] = INADMISSIBLE
                        accept[a] = False
    deferred = ~accept & awake
    solve_contacts_kernel(arb, stage, vel, angvel, inv_mass, inv_inertia, use_bias, passes, block_solve,
                          deferred)
    return features, pk, scale, m_eff, codes, accept, impulses(arb)


@numba.njit(cache=True)
def hybrid_substeps(arb, jt, stage, pos, angle, vel, angvel, inv_mass, inv_inertia, gx, gy, substeps,
                    use_bias, passes, relax_passes, block_solve, body_awake, arbiter_awake, joint_awake,
                    g_h, neighbours, rounds, mode, g_vec, n_base, depth, use_model, collect, x_mean,
                    x_inv_std, weights, biases, activation, members, width, lo, hi, threshold, cap,
                    defer_neighbours):
    """soft_step.run_substeps with the hybrid contact solve. Per substep (leading axis): codes and
    accept, and (collect, else no rows) features, pk, scale, m_eff and label (the impulses after
    the deferred solve); then tally[code]: the awake arbiters' codes over the step."""
    n = arb.body1.shape[0]
    n_features = n_base + N_ARBITER_EXTRA + 2 * N_SLOT_EXTRA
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
        substep_begin(arb, jt, stage, pos, angle, vel, angvel, inv_mass, inv_inertia, gx, gy, use_bias,
                      passes, body_awake, arbiter_awake, joint_awake)
        features, pk, scale, m_eff, codes, accept, label = _hybrid_solve(
            arb, stage, vel, angvel, inv_mass, inv_inertia, use_bias, passes, block_solve, arbiter_awake,
            g_h, neighbours, rounds, mode, g_vec, n_base, depth, use_model, x_mean, x_inv_std, weights,
            biases, activation, members, width, lo, hi, threshold, cap, defer_neighbours)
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
        substep_end(arb, jt, stage, pos, angle, vel, angvel, inv_mass, inv_inertia, relax_passes,
                    block_solve, arbiter_awake, joint_awake)
    return all_features, all_pk, all_scale, all_m_eff, all_codes, all_accept, all_label, tally


@numba.njit(cache=True)
def _learned_solve(arb, stage, vel, angvel, inv_mass, inv_inertia, use_bias, passes, block_solve, awake,
                   g_h, neighbours, rounds, mode, g_vec, n_base, depth, x_mean, x_inv_std, weights, biases,
                   activation, members, width):
    """SoftStepLearnedSolver.solve for one substep: the first `members` members' mean, clamped."""
    n = arb.body1.shape[0]
    features, pk, scale, _, _ = soft_features_kernel(
        arb, stage, vel, angvel, inv_mass, inv_inertia, use_bias, passes, block_solve, awake, g_h,
        neighbours, rounds, mode, g_vec, n_base, depth)
    out = np.zeros((members, n, 4))
    _forward(features, x_mean, x_inv_std, weights, biases, activation, members, out)
    predicted = np.zeros((n, 4))
    for a in range(n):
        for c in range(2):
            if c >= arb.count[a]:
                continue  # the slot mask: unused slots stay at pk (zero) and are not applied
            yn = 0.0
            yt = 0.0
            for m in range(members):
                yn += out[m, a, 2 * c]
                yt += out[m, a, 2 * c + 1]
            pn = max(pk[a, 2 * c] + scale[a] * (yn / members), 0.0)
            limit = arb.friction[a] * pn
            predicted[a, 2 * c] = pn
            predicted[a, 2 * c + 1] = min(max(pk[a, 2 * c + 1] + scale[a] * (yt / members), -limit), limit)
    apply_impulses(arb, awake, predicted, vel, angvel, inv_mass, inv_inertia)


@numba.njit(cache=True)
def learned_substeps(arb, jt, stage, pos, angle, vel, angvel, inv_mass, inv_inertia, gx, gy, substeps,
                     use_bias, passes, relax_passes, block_solve, body_awake, arbiter_awake, joint_awake,
                     g_h, neighbours, rounds, mode, g_vec, n_base, depth, x_mean, x_inv_std, weights,
                     biases, activation, members, width):
    """soft_step.run_substeps with the learned contact solve (none when nothing is awake)."""
    any_awake = arbiter_awake.any()
    for _ in range(substeps):
        substep_begin(arb, jt, stage, pos, angle, vel, angvel, inv_mass, inv_inertia, gx, gy, use_bias,
                      passes, body_awake, arbiter_awake, joint_awake)
        if any_awake:
            _learned_solve(arb, stage, vel, angvel, inv_mass, inv_inertia, use_bias, passes, block_solve,
                           arbiter_awake, g_h, neighbours, rounds, mode, g_vec, n_base, depth, x_mean,
                           x_inv_std, weights, biases, activation, members, width)
        substep_end(arb, jt, stage, pos, angle, vel, angvel, inv_mass, inv_inertia, relax_passes,
                    block_solve, arbiter_awake, joint_awake)
