"""The hybrid's gate: which predictions to accept, and why the others are deferred.

Per arbiter, in this order (the first failing check names the reason):
  out_of_domain  a feature lies outside the box spanned by the training data (plus a margin);
  uncertain      the ensemble's spread, in units of the tolerance, exceeds the threshold that
                 was calibrated on validation data to reach the target acceptance precision;
  inadmissible   clamping to the admissible set (Pn >= 0, |Pt| <= mu Pn) moves the prediction
                 by more than the tolerance. (The solver adds a second inadmissible check that
                 needs the world: no accepted contact may be left penetrating.)
The same code decides on recorded rows (calibration, evaluation, retraining) and in the step.
"""
import numpy as np

from learner.features import tolerance

ACCEPTED, OUT_OF_DOMAIN, UNCERTAIN, INADMISSIBLE = 0, 1, 2, 3
REASONS = {OUT_OF_DOMAIN: "out_of_domain", UNCERTAIN: "uncertain", INADMISSIBLE: "inadmissible"}
ALL_REASONS = ("no_model", "method_mismatch", "out_of_domain", "uncertain", "inadmissible")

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


def in_domain(model, features):
    return ((features >= model.domain_lo) & (features <= model.domain_hi)).all(axis=1)


def predict(model, features, pk, scale, count):
    """(mean impulses (N, 4), spread (N, 4)) of the ensemble, in impulse units."""
    out = model.forward(features) * slot_mask(count)[None]
    mean = pk + scale[:, None] * out.mean(axis=0)
    spread = scale[:, None] * out.std(axis=0)
    return mean, spread


def decide(model, features, pk, scale, m_eff, count, friction, g_dt, threshold=None):
    """(decision codes (N,), clamped predictions (N, 4), uncertainty (N,)).

    The model is evaluated only on in-domain rows. Uncertainty is the ensemble spread over the
    tolerance of the prediction; rows that never reach the model get +inf.
    """
    n = features.shape[0]
    codes = np.full(n, OUT_OF_DOMAIN, dtype=np.int64)
    predicted = pk.copy()
    uncertainty = np.full(n, np.inf)
    inside = np.flatnonzero(in_domain(model, features))
    if inside.size:
        mean, spread = predict(model, features[inside], pk[inside], scale[inside], count[inside])
        clamped = clamp(mean, friction[inside])
        g = g_dt[inside] if np.ndim(g_dt) else g_dt
        tol = tolerance(clamped, m_eff[inside], g)
        u = np.sqrt((spread * spread).sum(axis=1)) / tol
        moved = np.sqrt(((clamped - mean) ** 2).sum(axis=1))
        limit = model.threshold if threshold is None else threshold
        code = np.where(u > limit, UNCERTAIN, np.where(moved > tol, INADMISSIBLE, ACCEPTED))
        codes[inside] = code
        predicted[inside] = clamped
        uncertainty[inside] = u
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
