"""METRICS.md §1 on recorded rows (a dataset split or buffer cases): prediction rates and the
gate's precision and deferral. Training, retraining and the model's own report call these; the
measures that drive live worlds (teacher forcing, rollouts) are bench/teacher_forcing.py's.
"""
import numpy as np

from learner import gate
from learner.features import tolerance


def correct(p, p_ref, m_eff, g_dt, fraction=1.0):
    """§1: ||P - P_ref|| <= 0.05 ||P_ref|| + 0.01 m_eff |g| dt, per arbiter.

    `fraction` < 1 asks for a stricter tolerance (the gate may be calibrated that way).
    """
    err = np.sqrt(((p - p_ref) ** 2).sum(axis=1))
    return err <= fraction * tolerance(p_ref, m_eff, g_dt)


def rows_subset(rows, index):
    return {key: (value[index] if isinstance(value, np.ndarray) and value.ndim >= 1 else value)
            for key, value in rows.items()}


def hybrid_counts(codes, ok):
    """Acceptance precision and deferral by reason from gate codes and correctness."""
    n = codes.shape[0]
    accepted = codes == gate.ACCEPTED
    reasons = {name: int((codes == code).sum()) for code, name in gate.REASONS.items()}
    return {
        "accepted": int(accepted.sum()),
        "acceptance_precision": float(ok[accepted].mean()) if accepted.any() else None,
        "deferral_rate": float(1.0 - accepted.mean()) if n else None,
        "deferral_reasons": reasons,
        "useful_rate": float((accepted & ok).mean()) if n else None,
    }


def row_report(model, rows):
    """§1 on rows: prediction rates (warm start, K iterations, model) and the hybrid's gate.

    `rows` needs features, pk, p_ref, scale, m_eff, count, friction, g_dt and optionally warm.
    """
    n = rows["features"].shape[0]
    out = {"arbiters": int(n)}
    if n == 0:
        return out
    m_eff, g_dt, p_ref = rows["m_eff"], rows["g_dt"], rows["p_ref"]
    rates = {}
    if "warm" in rows:
        rates["warm_start"] = float(correct(rows["warm"], p_ref, m_eff, g_dt).mean())
    rates["k_iterations"] = float(correct(rows["pk"], p_ref, m_eff, g_dt).mean())
    if model is not None:
        mean, _ = gate.predict(model, rows["features"], rows["pk"], rows["scale"], rows["count"])
        learned = gate.clamp(mean, rows["friction"])
        rates["model"] = float(correct(learned, p_ref, m_eff, g_dt).mean())
        out["hybrid"] = gate_report(model, rows)
    out["prediction_rate"] = rates
    return out


def gate_report(model, rows):
    """The gate's decisions on rows, counted by hybrid_counts (g*dt per row: exact even where
    rows of one model's domain share it)."""
    codes, predicted, _ = gate.decide(model, rows["features"], rows["pk"], rows["scale"], rows["m_eff"],
                                      rows["count"], rows["friction"], rows["g_dt"])
    return hybrid_counts(codes, correct(predicted, rows["p_ref"], rows["m_eff"], rows["g_dt"]))


def report_by_family(model, rows, families):
    """row_report per family name (families: (N,) names) plus the pooled figures."""
    out = {}
    for family in sorted(set(families.tolist())):
        out[family] = row_report(model, rows_subset(rows, np.flatnonzero(families == family)))
    out["all"] = row_report(model, rows)
    return out
