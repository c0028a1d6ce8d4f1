"""The learned, hybrid and warm-start contact solves of box2d-lite, each one numba function, and
their whole-step kernels (docs/DESIGN.md, the learner's solvers and the hybrid)."""
import numba
import numpy as np

from engine.integrate import integrate_velocities
from engine.islands import island_roots
from engine.solvers.box2d_lite import iterate, lane_passes, scheduled_lanes
from engine.solvers.certified import certificate_limits, residuals
from engine.solvers.passes import masked_passes
from engine.solvers.whole_step import collide_phase, unpack
from learner.case_budget import best_offers
from learner.features import extract_into, impulses
from learner.forward import forward_into, mean_prediction
from learner.gate import ACCEPTED, CONVERGED, N_CODES, OUT_OF_DOMAIN, SKIPPED, UNCERTIFIED, decide_kernel
from learner.impulses import apply_impulses, touching_deferred


@numba.njit(cache=True)
def cheap_passes(arb, jt, bodies, k, accumulate, awake, joint_awake):
    """The model's K passes over the awake arbiters and joints; returns (warm start, impulses
    before the last pass), the features' two snapshots. With the remaining `iterations - K`
    passes the sequence is exactly the analytic solve."""
    warm = impulses(arb)
    if k == 0:
        return warm, warm.copy()
    lanes = scheduled_lanes(arb, bodies, awake)
    lane_passes(lanes, arb, jt, bodies, k - 1, accumulate, joint_awake)
    previous = impulses(arb)
    lane_passes(lanes, arb, jt, bodies, 1, accumulate, joint_awake)
    return warm, previous


@numba.njit(cache=True)
def featurise(arb, bodies, warm, previous, feature_args):
    """(features, scale, m_eff) of every arbiter; `feature_args` as solvers.feature_args makes them."""
    k, g_dt, neighbours, rounds, mode, g_vec, n_features = feature_args
    n = arb.body1.shape[0]
    features = np.zeros((n, n_features))
    scale = np.empty(n)
    m_eff = np.empty(n)
    if n:
        extract_into(arb, bodies, warm, previous, g_dt, neighbours, rounds, mode, g_vec, features, scale, m_eff)
    return features, scale, m_eff


@numba.njit(cache=True)
def learned_solve(arb, jt, bodies, iterations, accumulate, awake, joint_awake, feature_args, model, members,
                  passes_after):
    """The learned solver: K passes, then every awake arbiter's prediction applied; joints get the
    rest of the scene's `iterations`. With `passes_after` (the warm-start solver: `iterations` is
    then K), that many analytic passes over every awake arbiter and joint follow."""
    k = feature_args[0]
    warm, previous = cheap_passes(arb, jt, bodies, k, accumulate, awake, joint_awake)
    n = arb.body1.shape[0]
    if n:
        features, scale, _ = featurise(arb, bodies, warm, previous, feature_args)
        out = np.zeros((members, n, 4))
        forward_into(features, model, members, out)
        predicted = mean_prediction(out, members, impulses(arb), scale, arb.count, arb.friction, awake)
        apply_impulses(arb, awake, predicted, bodies)
    if jt.body1.shape[0] and iterations > k:
        # Joints only: no arbiter is in the mask.
        iterate(arb, jt, bodies, iterations - k, accumulate, np.zeros(n, np.bool_), joint_awake)
    if passes_after:
        iterate(arb, jt, bodies, passes_after, accumulate, awake, joint_awake)


@numba.njit(cache=True)
def barely_changed(size, before):
    """An island that gained or lost at most an eighth of its arbiters (one, if it is small)
    since the last step is still the island that failed."""
    return abs(size - before) <= max(1, before // 8)


@numba.njit(cache=True)
def skipping(root, size, streak, island_size, skip_after, retry_every):
    """(A,) arbiters whose island skips the network this step: it failed `skip_after` steps in a
    row while its arbiters barely changed, and this is not one of its retries."""
    out = np.zeros(root.shape[0], np.bool_)
    for a in range(root.shape[0]):
        r = root[a]
        out[a] = (streak[r] >= skip_after and barely_changed(size[r], island_size[r])
                  and streak[r] % retry_every != 0)
    return out


@numba.njit(cache=True)
def update_streaks(root, size, streak, island_size, failed, passed):
    """Carry each island's skip state to the next step: an island all of whose network answers
    failed (or were skipped) lengthens its streak; a certified answer, a change of more than
    barely_changed allows or no network call ends it."""
    any_failed = np.zeros(streak.shape[0], np.bool_)
    any_passed = np.zeros(streak.shape[0], np.bool_)
    for a in range(root.shape[0]):
        any_failed[root[a]] |= failed[a]
        any_passed[root[a]] |= passed[a]
    seen = np.zeros(streak.shape[0], np.bool_)
    for a in range(root.shape[0]):
        r = root[a]
        if seen[r]:
            continue
        seen[r] = True
        same = barely_changed(size[r], island_size[r])
        streak[r] = streak[r] + 1 if same and any_failed[r] and not any_passed[r] else 0
        island_size[r] = size[r]


@numba.njit(cache=True)
def hybrid_solve(arb, jt, bodies, iterations, accumulate, awake, joint_awake, feature_args, model, gate, islands,
                 adaptive, cut):
    """The hybrid's contact solve (docs/DESIGN.md, the hybrid).

    `gate` = (use_model, members, domain lo, domain hi, uncertainty threshold, velocity cap,
    certificate factor, neighbour hops, skip_after, retry_every): with use_model False (a
    world outside the model's scene-wide domain) only the cheap passes' certificate runs.
    `islands` = (streak, arbiters) per body, the skip state carried between steps: an island
    whose network answers failed the certificate `skip_after` steps in a row, with the same
    arbiters, skips the network (reason skipped), retrying every `retry_every` steps.

    `cut` = (floor, room), the world's case budget (case_budget.CaseBudget.cut): the step offers
    at most `room` deferred arbiters, those of the highest priorities above `floor`.

    Returns (codes, tally, offers, frozen): codes per arbiter (gate.ACCEPTED for learned,
    gate.CONVERGED, or the deferral reason), how many awake arbiters got each code, the rows
    offered to the buffer, best first, as one block (`offer_block`: their features and K-pass
    impulses, the impulses the deferred ended with as label, and their priorities, the
    certificate residual in tolerances, +inf outside the domain), and the arbiters frozen at the
    end of the remaining passes.
    """
    use_model, members, lo, hi, threshold, cap, certificate, hops, skip_after, retry_every = gate
    streak, island_size = islands
    k = min(feature_args[0], iterations)
    g_dt = feature_args[1]
    warm, previous = cheap_passes(arb, jt, bodies, k, accumulate, awake, joint_awake)
    n = arb.body1.shape[0]
    pk = impulses(arb)
    limit = certificate_limits(arb, bodies.inv_mass, g_dt, certificate)
    codes = np.full(n, CONVERGED, np.int64)
    priority = np.zeros(n)
    if k > 0:
        residual = residuals(arb, awake, bodies)
        need = awake & (residual >= limit)
    else:
        # No pass ran, so there is no converged answer: a kept warm start would be last step's
        # impulses applied again, and nothing would remove the velocity they leave, which then
        # grows step by step.
        residual = np.zeros(n)
        need = awake.copy()
    # Features only when something is left to predict or to buffer (a resting scene needs none).
    if need.any():
        features, scale, m_eff = featurise(arb, bodies, warm, previous, feature_args)
    else:
        features, scale, m_eff = np.zeros((n, feature_args[6])), np.ones(n), np.ones(n)

    # Islands that keep failing skip the network (their arbiters go straight to the passes).
    root = island_roots(arb.body1, arb.body2, bodies.inv_mass)
    size = np.zeros(bodies.vel.shape[0], np.int64)
    for a in range(n):
        size[root[a]] += 1
    skip = need & skipping(root, size, streak, island_size, skip_after, retry_every)
    codes[skip] = SKIPPED
    ask = need & ~skip
    rows = np.flatnonzero(ask)
    candidate = np.zeros(n, np.bool_)
    if rows.shape[0] and use_model:
        f = features if rows.shape[0] == n else features[rows]
        out = np.zeros((members, rows.shape[0], 4))
        forward_into(f, model, members, out)
        row_codes, row_predicted, _ = decide_kernel(out, f, lo, hi, pk[rows], scale[rows], m_eff[rows],
                                                    arb.count[rows], arb.friction[rows],
                                                    np.full(rows.shape[0], g_dt), threshold, cap)
        predicted = pk.copy()
        for i in range(rows.shape[0]):
            a = rows[i]
            codes[a] = row_codes[i]
            predicted[a] = row_predicted[i]
            candidate[a] = row_codes[i] == ACCEPTED
        apply_impulses(arb, candidate, predicted, bodies)
    else:
        for a in rows:
            codes[a] = OUT_OF_DOMAIN
    # The certificate, on the state with every candidate answer in place (and the buffer's
    # priorities: at K = 0 it is measured here for the first time).
    if rows.shape[0] or k == 0:
        residual = residuals(arb, awake, bodies)
    accept = np.zeros(n, np.bool_)
    for a in range(n):
        if not awake[a]:
            continue
        answered = codes[a] == CONVERGED or candidate[a]
        accept[a] = answered and residual[a] < limit[a]
        if answered and not accept[a]:
            codes[a] = UNCERTIFIED
        priority[a] = residual[a] / limit[a] if limit[a] > 0.0 and codes[a] != OUT_OF_DOMAIN else np.inf
    update_streaks(root, size, streak, island_size, skip | (ask & ~accept), ask & accept)
    # A kept answer within `hops` arbiters of a deferred one is deferred too (hops < 0: as many as
    # there are remaining passes): the remaining passes move the bodies they share, each pass
    # carries the change one arbiter further, and a kept answer would not follow.
    for _ in range(hops if hops >= 0 else iterations - k):
        kept = accept | ~awake
        if kept.all():
            break  # nothing deferred: nothing is near one
        near = touching_deferred(arb, kept, bodies.inv_mass)
        for a in range(n):
            if near[a] and accept[a]:
                accept[a] = False
                codes[a] = UNCERTIFIED
    deferred = awake & ~accept
    _, frozen, _, _ = masked_passes(arb, jt, bodies, iterations - k, accumulate, deferred, joint_awake, adaptive)
    tally = np.zeros(N_CODES, np.int64)
    for a in range(n):
        if awake[a]:
            tally[codes[a]] += 1
    offered = best_offers(deferred, priority, cut[0], cut[1])
    label = impulses(arb) if offered.shape[0] else pk  # what the deferred ended with (none offered: unread)
    return codes, tally, offer_block(arb, offered, features, scale, m_eff, pk, label, codes, priority), frozen


# An offer block's columns after the features: K-pass impulses, label, then one each of these.
OFFER_TAIL = ("scale", "m_eff", "count", "friction", "code", "priority")
OFFER_EXTRA = 8 + len(OFFER_TAIL)


@numba.njit(cache=True)
def offer_block(arb, rows, features, scale, m_eff, pk, label, codes, priority):
    """The offered `rows`, best first, as one (rows, features + OFFER_EXTRA) block: a step's
    cases cross into Python as one array, not eight (numba boxes each array it returns)."""
    k, n_features = rows.shape[0], features.shape[1]
    block = np.empty((k, n_features + OFFER_EXTRA))
    for i in range(k):
        a = rows[i]
        block[i, :n_features] = features[a]
        block[i, n_features:n_features + 4] = pk[a]
        block[i, n_features + 4:n_features + 8] = label[a]
        tail = n_features + 8
        block[i, tail] = scale[a]
        block[i, tail + 1] = m_eff[a]
        block[i, tail + 2] = arb.count[a]
        block[i, tail + 3] = arb.friction[a]
        block[i, tail + 4] = codes[a]
        block[i, tail + 5] = priority[a]
    return block


def offer_fields(block):
    """offer_block's block as CaseBudget.offer's (arrays in case_budget.FIELDS' order,
    priorities), with the dtypes the whole-step arrays had."""
    tail = block.shape[1] - len(OFFER_TAIL)
    features, pk, label = block[:, :tail - 8], block[:, tail - 8:tail - 4], block[:, tail - 4:tail]
    scale, m_eff, count, friction, code, priority = block[:, tail:].T
    arrays = (features, pk, label, scale, m_eff, count.astype(np.int64), friction, code.astype(np.int64))
    return arrays, priority


# ------------------------------------------------------------------ whole steps (no sleeping)


@numba.njit(cache=True, nogil=True)
def learned_step(t, iterations, feature_args, model, members, passes_after):
    """Collide phase, learned_solve and integrate in one call; returns (arbiter store, contacts)."""
    s = unpack(t)
    store, arb = collide_phase(*s)
    n = arb.body1.shape[0]
    learned_solve(arb, s.joints, s.bodies, iterations, s.accumulate_impulses, np.ones(n, np.bool_),
                  np.ones(s.joints.body1.shape[0], np.bool_), feature_args, model, members, passes_after)
    integrate_velocities(s.bodies, s.dt)
    return store, arb.count.sum()


@numba.njit(cache=True, nogil=True)
def hybrid_step(t, iterations, feature_args, model, gate, islands, adaptive, cut):
    """Collide phase, hybrid_solve and integrate in one call; returns (arbiter store, contacts)
    followed by hybrid_solve's results."""
    s = unpack(t)
    store, arb = collide_phase(*s)
    n = arb.body1.shape[0]
    codes, tally, offers, frozen = hybrid_solve(
        arb, s.joints, s.bodies, iterations, s.accumulate_impulses, np.ones(n, np.bool_),
        np.ones(s.joints.body1.shape[0], np.bool_), feature_args, model, gate, islands, adaptive, cut)
    integrate_velocities(s.bodies, s.dt)
    return store, arb.count.sum(), codes, tally, offers, frozen
