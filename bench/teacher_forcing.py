"""METRICS.md §1 and §2 in live worlds (teacher forcing) and §3 (rollouts against the chaos
envelope), for evaluate, the report and the tests; row-level §1 is learner/metrics.py's.
"""
import numpy as np

from bench import tracking
from engine import World
from engine.integrate import integrate_velocities
from learner import gate
from engine.solvers.certified import residuals
from learner.metrics import correct



def kept(codes):
    """Which hybrid decisions kept an answer (the network's or the cheap passes'), as a mask."""
    return (codes == gate.ACCEPTED) | (codes == gate.CONVERGED)

# ------------------------------------------------------------------ §3 rollouts
# bench/tracking.py owns §3; these wrap its verdict for reports.


def reference_rollouts(scene, steps):
    """(analytic rollout, chaos envelope) of a scene, shared by every solver measured on it."""
    reference = tracking.rollout(scene, steps)
    return reference, tracking.envelope(scene, steps, reference=reference)


def rollout_verdict(scene, solver, steps, reference=None):
    """§3 for one solver: per checkpoint error and envelope, tracks, exploded."""
    reference, env = reference if reference is not None else reference_rollouts(scene, steps)
    test = tracking.rollout(scene, steps, solver=solver)
    verdict = tracking.tracks(reference, test, env)
    marks = [{"step": c, "error": verdict.errors[c], "envelope": env.limit[c], "ok": verdict.errors[c] <= verdict.limits[c]}
             for c in sorted(verdict.errors)]
    return {"tracks": verdict.tracks, "exploded": not verdict.energy_peak <= verdict.energy_limit,
            "checkpoints": marks, "failures": verdict.failures()}


# ------------------------------------------------ §1 and §2 in live worlds


class WarmStartOnly:
    """The baseline: keep the warm start (last step's impulses), run no iterations at all."""

    kind = "warm_start"
    model_version = None

    def solve(self, world):
        return None


def teacher_forced(scene, solvers, steps, teacher=None):
    """§1 and §2 for several solvers on the analytic trajectory of `scene`.

    At every step each solver gets the same pre-solve state (after collide and pre-step) and
    its impulses and velocities are compared with the teacher's (default: the analytic solve;
    e.g. Box2DLiteSolver(iterations=100) for a converged teacher); then the analytic solve
    advances the world. Returns {name: measures}.
    """
    world = World(scene)
    analytic = world.solver
    teacher = analytic if teacher is None else teacher
    acc = {name: {"arbiters": 0, "correct": 0, "dv": [], "dw": [], "accepted": 0, "accepted_correct": 0,
                  "accepted_sound": 0, "reasons": {name: 0 for name in gate.ALL_REASONS}} for name in solvers}
    for _ in range(steps):
        world.collide()
        world.prestep()
        before = world.solve_state()
        results = {}
        for name, solver in solvers.items():
            world.set_solve_state(before)
            stats = solver.solve(world) or {}
            results[name] = (impulses_of(world), world.vel.copy(), world.angvel.copy(), stats,
                             getattr(solver, "last_decisions", None), contact_residuals(world))
        world.set_solve_state(before)
        teacher.solve(world)
        p_ref = impulses_of(world)
        ref_residual = contact_residuals(world)
        ref_vel, ref_angvel = world.vel.copy(), world.angvel.copy()
        if teacher is not analytic:
            world.set_solve_state(before)
            analytic.solve(world)
        n = p_ref.shape[0]
        if n:
            arb = world.arbiters
            m_eff = 1.0 / (world.inv_mass[arb.body1] + world.inv_mass[arb.body2])
            g_dt = float(np.hypot(*world.gravity) * world.dt)
            dynamic = world.inv_mass > 0
            for name, (p, vel, angvel, stats, decisions, residual) in results.items():
                a = acc[name]
                ok = correct(p, p_ref, m_eff, g_dt)
                # Never worse than the teacher's answer: it satisfies its contacts at least as well.
                sound = ok | (residual <= ref_residual)
                a["arbiters"] += n
                a["correct"] += int(ok.sum())
                a["dv"].append(np.sqrt(((vel - ref_vel) ** 2).sum(axis=1))[dynamic])
                a["dw"].append(np.abs(angvel - ref_angvel)[dynamic])
                if decisions is not None and len(decisions) == n:
                    accepted = kept(decisions)
                    a["accepted"] += int(accepted.sum())
                    a["accepted_correct"] += int((accepted & ok).sum())
                    a["accepted_sound"] += int((accepted & sound).sum())
                for reason, count in stats.get("deferral_reasons", {}).items():
                    a["reasons"][reason] += count
        integrate_velocities(world.bodies, world.dt)
        world.step_count += 1
    return acc


def teacher_forced_steps(reference_scene, configs, steps, compare_impulses=True):
    """§1 and §2 of whole steps: each configuration against a converged reference.

    `configs`: {name: (scene, solver or None)}, scenes with the reference's bodies (e.g. the
    same scene with fewer iterations, fewer substeps, or a learned solver). At every step each
    configuration's world is put in the reference trajectory's state and takes one step; its
    velocities (and, with `compare_impulses`, its impulses by §1) are compared with the
    reference's step from that state, and the reference advances. For box2d-lite this equals
    `teacher_forced` (the pre-solve state is a function of the state before the step), but it
    also compares methods whose step is not one solve (soft-step with another substep count).
    Returns {name: measures} in `teacher_forced`'s form, plus "solves" (arbiter solves the
    solver reported: learned + converged + deferred) so the deferral rate counts substeps too.
    """
    reference = World(reference_scene)
    worlds = {name: World(scene, solver=solver) for name, (scene, solver) in configs.items()}
    acc = {name: {"arbiters": 0, "correct": 0, "dv": [], "dw": [], "accepted": 0, "accepted_correct": 0,
                  "accepted_sound": 0, "solves": 0, "impulse_steps": 0,
                  "reasons": {name: 0 for name in gate.ALL_REASONS}} for name in configs}
    dynamic = reference.inv_mass > 0
    g_dt = float(np.hypot(*reference.gravity) * reference.dt)
    for _ in range(steps):
        results = {}
        for name, world in worlds.items():
            tracking.copy_state(world, reference)
            stats = world.step() or {}
            results[name] = (impulses_of(world), world.vel.copy(), world.angvel.copy(), stats,
                             getattr(world.solver, "last_decisions", None), contact_residuals(world))
        reference.step()
        p_ref = impulses_of(reference)
        ref_residual = contact_residuals(reference)
        n = p_ref.shape[0]
        arb = reference.arbiters
        m_eff = 1.0 / (reference.inv_mass[arb.body1] + reference.inv_mass[arb.body2])
        for name, (p, vel, angvel, stats, decisions, residual) in results.items():
            a = acc[name]
            a["solves"] += int(stats.get("learned", 0)) + int(stats.get("converged", 0)) + int(stats.get("deferred", 0))
            for reason, count in stats.get("deferral_reasons", {}).items():
                a["reasons"][reason] += count
            if not n:
                continue  # a free flight: every solver is exact there (teacher_forced skips it too)
            a["arbiters"] += n
            a["dv"].append(np.sqrt(((vel - reference.vel) ** 2).sum(axis=1))[dynamic])
            a["dw"].append(np.abs(angvel - reference.angvel)[dynamic])
            # Same state, same method: the same arbiters in the same order (checked, not assumed).
            if compare_impulses and p.shape == p_ref.shape:
                ok = correct(p, p_ref, m_eff, g_dt)
                a["correct"] += int(ok.sum())
                a["impulse_steps"] += n
                if decisions is not None and len(decisions) == n:
                    accepted = kept(decisions)
                    a["accepted"] += int(accepted.sum())
                    a["accepted_correct"] += int((accepted & ok).sum())
                    a["accepted_sound"] += int((accepted & (ok | (residual <= ref_residual))).sum())
    return acc


def contact_residuals(world):
    """(A,) how far one more solve of each arbiter, alone, would move its impulses
    (certified.residuals: the certificate's measure) in the world's current state."""
    arb = world.arbiters
    return residuals(arb, np.ones(arb.body1.shape[0], np.bool_), world.bodies)


def impulses_of(world):
    arb = world.arbiters
    return np.stack((arb.pn[:, 0], arb.pt[:, 0], arb.pn[:, 1], arb.pt[:, 1]), axis=1)


def summarise_teacher_forced(acc):
    """Totals of teacher_forced (possibly summed over launches) as rates and errors."""
    out = {}
    for name, a in acc.items():
        dv = np.concatenate(a["dv"]) if a["dv"] else np.zeros(0)
        dw = np.concatenate(a["dw"]) if a["dw"] else np.zeros(0)
        n = a["arbiters"]
        # teacher_forced_steps counts the arbiters whose impulses were compared separately.
        compared = a.get("impulse_steps", n)
        entry = {
            "arbiters": n,
            "prediction_rate": a["correct"] / compared if compared else None,
            "one_step": {"dv_max": float(dv.max()) if dv.size else 0.0,
                         "dv_rms": float(np.sqrt((dv ** 2).mean())) if dv.size else 0.0,
                         "dw_max": float(dw.max()) if dw.size else 0.0,
                         "dw_rms": float(np.sqrt((dw ** 2).mean())) if dw.size else 0.0},
        }
        if a["accepted"] or sum(a["reasons"].values()):
            deferred = sum(a["reasons"].values())
            entry["hybrid"] = {
                "accepted": a["accepted"],
                "acceptance_precision": a["accepted_correct"] / a["accepted"] if a["accepted"] else None,
                "sound_precision": a.get("accepted_sound", 0) / a["accepted"] if a["accepted"] else None,
                "deferral_rate": (deferred / a["solves"] if a.get("solves")
                                  else deferred / n if n else None),
                "deferral_reasons": {k: v for k, v in a["reasons"].items()},
            }
        out[name] = entry
    return out


def merge_teacher_forced(total, acc):
    for name, a in acc.items():
        if name not in total:
            total[name] = a
            continue
        t = total[name]
        for key in ("arbiters", "correct", "accepted", "accepted_correct", "accepted_sound", "solves", "impulse_steps"):
            if key in a:
                t[key] = t.get(key, 0) + a[key]
        t["dv"] += a["dv"]
        t["dw"] += a["dw"]
        for reason, count in a["reasons"].items():
            t["reasons"][reason] += count
    return total
