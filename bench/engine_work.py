"""Rows of `bench engine` for the work-saving options: adaptive iterations and sleeping.

Each configuration runs beside the plain method in the same process, repeats interleaved so
machine noise hits both alike; the figures are medians and the ratios are what to quote
(METRICS.md §4). The adaptive rows count the thread's CPU time (time.thread_time): on a shared
machine the wall clock also counts the time other processes hold the core, which swamps a
difference of microseconds. Tracking verdicts use bench/tracking.py (METRICS.md §3).
"""
import statistics
import time

import numpy as np

from engine import World, load_scene, scene_from_dict
from engine.catalog import scene_dict, solver_scene
from engine.solvers.adaptive import DEFAULTS, PROTOTYPE, AdaptiveSolver
from engine.solvers.box2d_lite import Box2DLiteSolver
from bench.tracking import copy_state, envelope, kinetic_energy, rollout, tracks

LAUNCHES = (-5.0, -2.5, 0.0, 2.5, 5.0)
_clock = time.thread_time


class _TimedSolver:
    """Adds up the time spent in the contact solve. Its worlds take the step made of separate
    kernel calls (World.separate_calls; a wrapper would otherwise get the one-call collide
    phase), so these rows show that path and the share of it the solve takes."""

    name = "analytic"

    def __init__(self, inner):
        self.inner, self.seconds = inner, 0.0

    def solve(self, world):
        start = _clock()
        out = self.inner.solve(world)
        self.seconds += _clock() - start
        return out


# The adaptive configurations measured beside the plain method: the default, the same without
# rejoining, the prototype's "convergence freeze" (LEARNING-NOTES.md), and the default's
# tolerance factor swept for the cost-against-tracking curve.
ADAPTIVE_CONFIGS = {
    "adaptive": {},
    "no rejoin": {"rejoin": False},
    "prototype": dict(PROTOTYPE),
    "judged every 2nd": {"check_every": 2},
}
CURVE_FACTORS = (3.0, 10.0, 30.0, 100.0)
# Controls judged by the same verdicts: the plain solve one iteration dearer and two cheaper.
CONTROLS = {"plain 11 it": 11, "plain 8 it": 8}
# The better-posed verdict (bench/tracking.py options): five perturbation seeds and the
# solver's sensitivity on both sides (9 and 11 iterations).
ROBUST_SEEDS = (0, 1, 2, 3, 4)


def _adaptive(kwargs):
    return lambda: AdaptiveSolver(**kwargs)


def _plain(iterations=None):
    return lambda: Box2DLiteSolver(iterations)


def _configs():
    """name -> solver factory, for timing and for the verdicts."""
    out = {"plain": _plain()}
    out.update({name: _adaptive(kw) for name, kw in ADAPTIVE_CONFIGS.items()})
    out.update({f"tol x{f:g}": _adaptive({"tolerance_factor": f}) for f in CURVE_FACTORS
                if f != DEFAULTS.adaptive_tolerance_factor})
    out.update({name: _plain(n) for name, n in CONTROLS.items()})
    return out


def _time_rollouts(scene, makers, steps, repeats):
    """Median us per step and mean arbiter passes per step of each configuration's own rollout,
    the worlds stepped in turn (one step each) so noise hits all alike."""
    step_us = {k: [] for k in makers}
    solve_us = {k: [] for k in makers}
    passes = {}
    for repeat in range(repeats + 1):  # the first round warms up (JIT)
        solvers = {k: make() for k, make in makers.items()}
        worlds = {k: World(scene, solver=solver) for k, solver in solvers.items()}
        for world in worlds.values():
            world.separate_calls = isinstance(world.solver, _TimedSolver)
        seconds = dict.fromkeys(makers, 0.0)
        total = dict.fromkeys(makers, 0)
        names = list(worlds)
        for i in range(steps):
            # Rotated each step: a world stepped right after another kind of step pays for
            # the caches that one left, and every configuration should pay alike.
            for name in names[i % len(names):] + names[:i % len(names)]:
                world = worlds[name]
                start = _clock()
                stats = world.step()
                seconds[name] += _clock() - start
                n_iter = getattr(getattr(world.solver, "inner", world.solver), "iterations", None)
                total[name] += (stats or {}).get("arbiter_passes",
                                                 (n_iter or world.iterations) * world.arbiter_count)
        if repeat:
            for name in makers:
                step_us[name].append(seconds[name] / steps * 1e6)
                if isinstance(solvers[name], _TimedSolver):
                    solve_us[name].append(solvers[name].seconds / steps * 1e6)
        passes = {k: v / steps for k, v in total.items()}
    return ({k: statistics.median(v) for k, v in step_us.items()},
            {k: statistics.median(v) for k, v in solve_us.items() if v}, passes)


def fixed_part(scene, steps, repeats):
    """The share of the plain one-call step that no contact solve can save: on each state of
    the plain rollout, the step with zero passes (broad phase, collide, forces, pre-step,
    integrate, the call and its Python) beside the plain step itself, both timed on the same
    states. Returns (plain us, zero-pass us), medians of repeats."""
    plain_us, fixed_us = [], []
    for repeat in range(repeats + 1):  # the first round warms up (JIT)
        plain, probe = World(scene), World(scene, solver=Box2DLiteSolver(0))
        seconds = [0.0, 0.0]
        for _ in range(steps):
            copy_state(probe, plain)
            start = _clock()
            probe.step()
            seconds[1] += _clock() - start
            start = _clock()
            plain.step()
            seconds[0] += _clock() - start
        if repeat:
            plain_us.append(seconds[0] / steps * 1e6)
            fixed_us.append(seconds[1] / steps * 1e6)
    return statistics.median(plain_us), statistics.median(fixed_us)


def adaptive_rows(steps=300, repeats=5, launches=LAUNCHES):
    """bomb_pyramid: plain against each adaptive configuration over a `steps`-step rollout, the
    same through the separate calls (with the solve's share), and the tracking verdicts on
    `launches` (held out: the defaults were chosen on other launches)."""
    scene = load_scene("bomb_pyramid")
    configs = _configs()
    step, solve, passes = _time_rollouts(scene, configs, steps, repeats)
    # The separate calls run other code than the one-call step: timed apart, against the plain
    # one-call step again, and scaled to the first group's plain figure.
    separate = {"plain": configs["plain"],
                "plain, separate calls": lambda: _TimedSolver(Box2DLiteSolver()),
                "adaptive, separate calls": lambda: _TimedSolver(AdaptiveSolver())}
    step2, solve2, passes2 = _time_rollouts(scene, separate, steps, repeats)
    scale = step["plain"] / step2["plain"]
    for name in list(separate)[1:]:
        step[name] = step2[name] * scale
        solve[name] = solve2[name] * scale
        passes[name] = passes2[name]
    plain_us, fixed_us = fixed_part(scene, steps, repeats)
    judged = {k: v for k, v in configs.items() if k != "plain"}
    verdicts = []
    for x in launches:
        s = load_scene("bomb_pyramid", {"x": x})
        ref = rollout(s, steps)
        env = envelope(s, steps, reference=ref)
        robust = envelope(s, steps, reference=ref, seeds=ROBUST_SEEDS, two_sided=True)
        row = {"x": x}
        for name, make in judged.items():
            test = rollout(s, steps, solver=make())
            row[name] = {"metrics": tracks(ref, test, env), "robust": tracks(ref, test, robust)}
        verdicts.append(row)
    return {"step_us": step, "solve_us": solve, "passes_per_step": passes, "verdicts": verdicts,
            "judged": list(judged), "fixed": {"plain_us": plain_us, "zero_pass_us": fixed_us}}


def adaptive_cost_rows(names=("bomb_pyramid", "pyramid_20"), steps=300, repeats=5):
    """Adaptive iterations' step against the plain one-call step on each scene: us per step
    (thread time, the two rollouts stepped in turn), their ratio, and the arbiter passes each
    ran per step."""
    makers = {"plain": _plain(), "adaptive": _adaptive({})}
    rows = []
    for name in names:
        step, _, passes = _time_rollouts(load_scene(name), makers, steps, repeats)
        rows.append({"scene": name, "steps": steps, "step_us": step, "passes_per_step": passes})
    return rows


def print_adaptive_cost(rows):
    print(f"adaptive iterations against the plain step ({rows[0]['steps'] if rows else 0}-step rollouts in turn, "
          "median of repeats):")
    print(f"{'scene':<16}{'plain us':>10}{'adaptive us':>13}{'step x':>8}{'plain passes':>14}"
          f"{'adaptive passes':>17}{'passes x':>10}")
    for r in rows:
        us, p = r["step_us"], r["passes_per_step"]
        print(f"{r['scene']:<16}{us['plain']:>10.1f}{us['adaptive']:>13.1f}{us['adaptive'] / us['plain']:>8.2f}"
              f"{p['plain']:>14.0f}{p['adaptive']:>17.0f}{p['adaptive'] / p['plain']:>10.2f}")


def soft_adaptive_rows(names=("tall_stack_20", "pyramid_11"), steps=300, repeats=5):
    """soft-step with adaptive iterations beside the plain method (and the same with a zero
    tolerance, which freezes nothing, for the pass count): us per step, the share of contact
    passes run, and how far the bodies end from the plain rollout's."""
    rows = []
    for name in names:
        options = {"plain": {}, "adaptive": {"adaptive": True},
                   "every pass": {"adaptive": True, "adaptive_tolerance_factor": 0.0}}
        makers = {k: (lambda o=o: World(solver_scene(name, "soft-step", o))) for k, o in options.items()}
        step_us = {k: [] for k in makers}
        for repeat in range(repeats + 1):  # the first round warms up (JIT)
            worlds = {k: make() for k, make in makers.items()}
            seconds = dict.fromkeys(makers, 0.0)
            passes = dict.fromkeys(makers, 0)
            for _ in range(steps):
                for k, world in worlds.items():
                    start = _clock()
                    stats = world.step()
                    seconds[k] += _clock() - start
                    passes[k] += stats.get("arbiter_passes", 0)
            if repeat:
                for k in makers:
                    step_us[k].append(seconds[k] / steps * 1e6)
        rows.append({"scene": name, "steps": steps, "step_us": {k: statistics.median(v) for k, v in step_us.items()},
                     "passes_x": passes["adaptive"] / max(passes["every pass"], 1),
                     "max_distance": float(np.abs(worlds["adaptive"].pos - worlds["plain"].pos).max())})
    return rows


def _with_side_box(rows, sleep, iterations=10):
    """pyramid_N plus a 50 kg box resting far to the side: the bomb, launched later by hand."""
    data = scene_dict(f"pyramid_{rows}")
    data["bodies"].append({"size": [1, 1], "mass": 50.0, "friction": 0.2, "position": [-40.0, 0.5],
                           "rotation": 0.0, "velocity": [0, 0], "angular_velocity": 0.0})
    data["iterations"] = iterations
    if sleep:
        data["solver"] = {"method": "box2d-lite", "sleep": True}
    return scene_from_dict(data)


def _outcome(world):
    dynamic = world.inv_mass > 0
    y = world.pos[dynamic, 1]
    mass = 1.0 / world.inv_mass[dynamic]
    g = float(np.hypot(*world.gravity))
    return {"mean_height": float(y.mean()), "max_height": float(y.max()),
            "energy": float((mass * g * y).sum() + kinetic_energy(world))}


def sleep_rows(rows=20, settle_steps=300, timed_steps=60, repeats=5, after_bomb=300,
               launches=(0.0, 4.7, 9.0)):
    """A settled pyramid asleep against awake; then a bomb dropped on it, with and without."""
    awake, asleep = World(_with_side_box(rows, False)), World(_with_side_box(rows, True))
    awake.step(settle_steps)
    asleep.step(settle_steps)
    samples = {"awake": [], "asleep": []}
    for repeat in range(repeats + 1):
        for name, world in (("awake", awake), ("asleep", asleep)):
            start = time.perf_counter()
            world.step(timed_steps)
            if repeat:
                samples[name].append((time.perf_counter() - start) / timed_steps * 1e6)
    step = {k: statistics.median(v) for k, v in samples.items()}
    sleeping = asleep.sleep.sleeping_bodies
    bomb = asleep.n_bodies - 1
    outcomes = []
    for x in launches:
        out = {"x": x}
        for name, sleep in (("awake", False), ("asleep", True)):
            world = World(_with_side_box(rows, sleep))
            world.step(settle_steps)
            world.set_body(bomb, position=(x, 30.0), velocity=(0.0, -15.0), rotation=0.3)
            woke = 0
            for _ in range(after_bomb):
                world.step()
                if sleep:
                    woke = max(woke, int(world.sleep.awake[1:bomb].sum()))
            out[name] = _outcome(world)
            if sleep:
                out["pyramid_bodies_woken"] = woke
        outcomes.append(out)
    return {"step_us": step, "sleeping_bodies": sleeping, "bodies": asleep.n_bodies - 1,
            "outcomes": outcomes, "pyramid_bodies": bomb - 1}


# Launch-averaged outcome statistics agree when within this fraction of each other.
OUTCOME_TOLERANCE = 0.02


def _worst(verdict):
    return max(verdict.errors[c] / verdict.limits[c] for c in verdict.errors)


def print_soft_rows(rows):
    print(f"\nsoft-step with adaptive iterations ({rows[0]['steps'] if rows else 0} steps, median of repeats):")
    print(f"{'scene':<16}{'plain us':>10}{'adaptive us':>13}{'step x':>8}{'passes x':>10}{'end distance m':>16}")
    for r in rows:
        us = r["step_us"]
        print(f"{r['scene']:<16}{us['plain']:>10.1f}{us['adaptive']:>13.1f}{us['adaptive'] / us['plain']:>8.2f}"
              f"{r['passes_x']:>10.2f}{r['max_distance']:>16.2g}")


def print_rows(adaptive, sleep):
    a = adaptive
    base = "plain"
    print("\nadaptive iterations, bomb_pyramid, 300-step rollouts stepped in turn (median of repeats):")
    print(f"{'config':<26}{'step us':>9}{'solve us':>10}{'passes/step':>13}{'step x':>8}{'passes x':>10}")
    for k in a["step_us"]:
        solve = f"{a['solve_us'][k]:>10.1f}" if k in a["solve_us"] else f"{'-':>10}"
        print(f"{k:<26}{a['step_us'][k]:>9.1f}{solve}{a['passes_per_step'][k]:>13.0f}"
              f"{a['step_us'][k] / a['step_us'][base]:>8.2f}"
              f"{a['passes_per_step'][k] / a['passes_per_step'][base]:>10.2f}")
    print("(target: adaptive step <= 0.60x plain, and tracking; the solve's own time shows only "
          "through the separate calls, the one-call step times the whole step)")
    f = a["fixed"]["zero_pass_us"] / a["fixed"]["plain_us"]
    print(f"the step with zero passes, on the plain rollout's states: {a['fixed']['zero_pass_us']:.1f} us "
          f"against {a['fixed']['plain_us']:.1f} us plain, {f:.2f}x: a solve running a share q of the plain "
          f"passes at the plain kernel's cost per pass costs at least {f:.2f} + {1 - f:.2f} q of the step, "
          + (f"so 0.60x needs q <= {(0.6 - f) / (1 - f):.2f}" if f < 0.6 else
             "so 0.60x is below what the step costs with no passes at all"))
    print(f"{'config':<26}{'passes x':>10}{'floor x':>9}{'step x':>8}")
    for k in a["step_us"]:
        q = a["passes_per_step"][k] / a["passes_per_step"][base]
        print(f"{k:<26}{q:>10.2f}{f + (1 - f) * q:>9.2f}{a['step_us'][k] / a['step_us'][base]:>8.2f}")
    n = len(a["verdicts"])
    print(f"tracking on {n} held-out launches (METRICS.md §3; 'robust': 5 perturbation seeds, 9 and 11 "
          "iterations): step x, launches tracked, worst error/limit per launch:")
    for name in a["judged"]:
        for kind in ("metrics", "robust"):
            vs = [v[name][kind] for v in a["verdicts"]]
            print(f"  {name:<20}{a['step_us'][name] / a['step_us'][base]:>6.2f}x  {kind:<8}"
                  f"{sum(v.tracks for v in vs)}/{len(vs)}  " + " ".join(f"{_worst(v):.2f}" for v in vs))
    s = sleep
    print(f"\nsleeping, settled pyramid_20 (+ a resting box): {s['sleeping_bodies']}/{s['bodies']} bodies asleep")
    print(f"  awake step {s['step_us']['awake']:.1f} us, sleeping step {s['step_us']['asleep']:.2f} us: "
          f"{s['step_us']['asleep'] / s['step_us']['awake']:.3f}x (target 0.1x)")
    print("  a bomb dropped on it (300 steps later):")
    for o in s["outcomes"]:
        print(f"  x={o['x']:+.1f}: woke {o['pyramid_bodies_woken']}/{s['pyramid_bodies']} pyramid bodies; " + ", ".join(
            f"{k} {o['awake'][k]:.3f} vs {o['asleep'][k]:.3f}" for k in ("mean_height", "max_height", "energy")))
    for k in ("mean_height", "max_height", "energy"):
        awake = statistics.mean(o["awake"][k] for o in s["outcomes"])
        asleep = statistics.mean(o["asleep"][k] for o in s["outcomes"])
        rel = abs(asleep - awake) / abs(awake)
        print(f"  launch mean {k}: awake {awake:.3f}, sleeping {asleep:.3f}, "
              f"differ by {100 * rel:.2f}% ({'same' if rel <= OUTCOME_TOLERANCE else 'DIFFERENT'} within "
              f"{100 * OUTCOME_TOLERANCE:.0f}%)")
