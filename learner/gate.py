"""The hybrid's gate: the codes of its decisions, and the checks on a prediction's own row
(docs/DESIGN.md, the hybrid)."""
import numba
import numpy as np

from engine.tolerance import tolerance

ACCEPTED, OUT_OF_DOMAIN, UNCERTAIN, INADMISSIBLE, UNCERTIFIED, SKIPPED, CONVERGED = range(7)
REASONS = {OUT_OF_DOMAIN: "out_of_domain", UNCERTAIN: "uncertain", INADMISSIBLE: "inadmissible",
           UNCERTIFIED: "uncertified", SKIPPED: "skipped"}
ALL_REASONS = ("no_model", "method_mismatch", *REASONS.values())  # the scene-wide two, then the step's


# Gate code -> reason name ("" for the two kept answers, which never reach the buffer).
CODE_NAMES = [REASONS.get(code, "") for code in range(7)]
N_CODES = len(CODE_NAMES)

# Margin around the training box, as a fraction of each feature's range: held-out launches of a
# trained family stray a little past the extremes they were trained on.
DOMAIN_MARGIN = 0.05


def slot_mask(count):
    """(N, 4) 1 where the slot is in use."""
    mask = np.ones((count.shape[0], 4))
    mask[count < 2, 2:] = 0.0
    return mask


def clamp(p, friction):
    """Project impulses (N, 4) onto Pn >= 0, |Pt| <= mu Pn, per slot."""
    out = p.copy()
    for c in (0, 2):
        out[:, c] = np.maximum(out[:, c], 0.0)
        limit = friction * out[:, c]
        out[:, c + 1] = np.clip(out[:, c + 1], -limit, limit)
    return out


def domain_bounds(features):
    lo = features.min(axis=0)
    hi = features.max(axis=0)
    pad = DOMAIN_MARGIN * (hi - lo) + 1e-9
    return lo - pad, hi + pad


def predict(model, features, pk, scale, count):
    """(mean impulses (N, 4), spread (N, 4)) of the ensemble, in impulse units."""
    out = model.forward(features) * slot_mask(count)[None]
    mean = pk + scale[:, None] * out.mean(axis=0)
    spread = scale[:, None] * out.std(axis=0)
    return mean, spread


def decide(model, features, pk, scale, m_eff, count, friction, g_dt, threshold=None):
    """(decision codes (N,), clamped predictions (N, 4), uncertainty (N,)).

    `threshold` overrides the model's calibrated uncertainty threshold (None: the model's own).

    The ensemble runs once over all rows (one batched matmul per layer); one numba pass then
    applies the checks. Uncertainty is the ensemble spread over the tolerance of the
    prediction; out-of-domain rows get +inf and keep pk as their "prediction".
    """
    n = features.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64), pk.copy(), np.zeros(0)
    out = model.forward(features)
    limit = model.threshold if threshold is None else threshold
    g = np.full(n, g_dt) if np.ndim(g_dt) == 0 else np.ascontiguousarray(g_dt, dtype=np.float64)
    return decide_kernel(out, features, model.domain_lo, model.domain_hi, pk, scale, m_eff,
                         count, friction, g, float(limit), float(model.velocity_cap))


@numba.njit(cache=True)
def decide_kernel(out, features, lo, hi, pk, scale, m_eff, count, friction, g_dt, threshold, cap):
    members, n = out.shape[0], out.shape[1]
    codes = np.empty(n, dtype=np.int64)
    predicted = pk.copy()
    uncertainty = np.full(n, np.inf)
    mean = np.empty(4)
    raw = np.empty(4)
    for a in range(n):
        inside = True
        for f in range(features.shape[1]):
            if not (lo[f] <= features[a, f] <= hi[f]):
                inside = False
                break
        if not inside:
            codes[a] = OUT_OF_DOMAIN
            continue
        slots = 4 if count[a] == 2 else 2
        var = 0.0
        for j in range(4):
            if j >= slots:
                mean[j] = 0.0
                raw[j] = 0.0
                continue
            s1 = 0.0
            for m in range(members):
                s1 += out[m, a, j]
            mu = s1 / members
            s2 = 0.0
            for m in range(members):
                d = out[m, a, j] - mu
                s2 += d * d
            var += s2 / members * scale[a] * scale[a]
            raw[j] = pk[a, j] + scale[a] * mu
        # Clamp onto the admissible set: Pn >= 0, |Pt| <= mu Pn.
        moved2 = 0.0
        p2 = 0.0
        for c in range(0, slots, 2):
            pn = max(raw[c], 0.0)
            limit = friction[a] * pn
            pt = min(max(raw[c + 1], -limit), limit)
            moved2 += (pn - raw[c]) ** 2 + (pt - raw[c + 1]) ** 2
            p2 += pn * pn + pt * pt
            predicted[a, c] = pn
            predicted[a, c + 1] = pt
        for j in range(slots, 4):
            predicted[a, j] = 0.0
        tol = tolerance(np.sqrt(p2), m_eff[a], g_dt[a])
        spread = np.sqrt(var)
        u = spread / tol
        uncertainty[a] = u
        if u > threshold or spread / m_eff[a] > cap:
            codes[a] = UNCERTAIN
        elif np.sqrt(moved2) > tol:
            codes[a] = INADMISSIBLE
        else:
            codes[a] = ACCEPTED
    return codes, predicted, uncertainty


def calibrate(uncertainty, correct, eligible, target_precision):
    """The largest threshold whose accepted eligible rows are at least target_precision correct.

    `eligible` are the rows that pass every other check (in domain, admissible). Returns
    (threshold, accepted fraction of eligible, precision at that threshold).
    """
    u = uncertainty[eligible]
    ok = correct[eligible]
    if u.size == 0:
        return 0.0, 0.0, 1.0
    order = np.argsort(u, kind="stable")
    u, ok = u[order], ok[order]
    precision = np.cumsum(ok) / np.arange(1, u.size + 1)
    # Only cut between distinct values, so a threshold accepts exactly the prefix it names.
    last_of_value = np.r_[u[1:] != u[:-1], True]
    good = np.flatnonzero((precision >= target_precision) & last_of_value & np.isfinite(u))
    if good.size == 0:
        return 0.0, 0.0, 1.0
    i = good[-1]
    return float(u[i]), float((i + 1) / u.size), float(precision[i])
