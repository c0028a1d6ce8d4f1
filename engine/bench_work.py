"""Rows of `bench engine` for the work-saving options: adaptive iterations and sleeping.

Each configuration runs beside the plain method in the same process, repeats interleaved so
machine noise hits both alike; the figures are medians and the ratios are what to quote
(METRICS.md §4). Tracking verdicts use engine/tracking.py (METRICS.md §3).
"""
import statistics
import time

import numpy as np

from engine import World, load_scene, scene_from_dict
from engine.catalog import scene_dict
from engine.solvers.adaptive import AdaptiveSolver
from engine.solvers.box2d_lite import Box2DLiteSolver
from engine.tracking import envelope, kinetic_energy, rollout, tracks

LAUNCHES = (-5.0, -2.5, 0.0, 2.5, 5.0)


class _TimedSolver:
    """Adds up the time spent in the contact solve."""

    def __init__(self, inner):
        self.inner, self.seconds = inner, 0.0

    def solve(self, world):
        start = time.perf_counter()
        out = self.inner.solve(world)
        self.seconds += time.perf_counter() - start
        return out


# The adaptive configurations measured beside the plain method: the prototype's settings, the
# same without rejoining, and the cheapest (the METRICS.md §1 tolerance itself, no rejoining).
ADAPTIVE_CONFIGS = {
    "adaptive": {},
    "no rejoin": {"rejoin": False},
    "tol x1, no rejoin": {"tolerance_factor": 1.0, "rejoin": False},
}
# Controls judged by the same verdicts: the plain solve one iteration dearer and two cheaper.
CONTROLS = {"plain 11 it": 11, "plain 8 it": 8}
# The better-posed verdict (engine/tracking.py options): five perturbation seeds and the
# solver's sensitivity on both sides (9 and 11 iterations).
ROBUST_SEEDS = (0, 1, 2, 3, 4)


def _makers():
    out = {"plain": Box2DLiteSolver}
    for name, kwargs in ADAPTIVE_CONFIGS.items():
        out[name] = (lambda kw: lambda: AdaptiveSolver(**kw))(kwargs)
    return out


def adaptive_rows(steps=300, repeats=5, launches=LAUNCHES):
    """bomb_pyramid: plain against each adaptive configuration over a `steps`-step rollout
    (each its own rollout; the worlds step in turn, one step each, so noise hits all alike),
    and the tracking verdicts."""
    scene = load_scene("bomb_pyramid")
    makers = _makers()
    step_us = {k: [] for k in makers}
    solve_us = {k: [] for k in makers}
    passes = {}
    for repeat in range(repeats + 1):  # the first round warms up (JIT)
        solvers = {k: _TimedSolver(make()) for k, make in makers.items()}
        worlds = {k: World(scene, solver=solver) for k, solver in solvers.items()}
        seconds = dict.fromkeys(makers, 0.0)
        total = dict.fromkeys(makers, 0)
        for _ in range(steps):
            for name, world in worlds.items():
                start = time.perf_counter()
                stats = world.step()
                seconds[name] += time.perf_counter() - start
                total[name] += stats.get("arbiter_passes", world.iterations * world.arbiters.body1.shape[0])
        if repeat:
            for name in makers:
                step_us[name].append(seconds[name] / steps * 1e6)
                solve_us[name].append(solvers[name].seconds / steps * 1e6)
        passes = {k: v / steps for k, v in total.items()}
    step = {k: statistics.median(v) for k, v in step_us.items()}
    solve = {k: statistics.median(v) for k, v in solve_us.items()}
    judged = {**{k: (lambda kw: lambda: AdaptiveSolver(**kw))(kw) for k, kw in ADAPTIVE_CONFIGS.items()},
              **{k: (lambda n: lambda: Box2DLiteSolver(n))(n) for k, n in CONTROLS.items()}}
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
            "judged": list(judged)}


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


def print_rows(adaptive, sleep):
    a = adaptive
    print("\nadaptive iterations, bomb_pyramid, 300-step rollouts stepped in turn (median of repeats):")
    print(f"{'config':<20}{'step us':>9}{'solve us':>10}{'passes/step':>13}{'step x':>8}{'solve x':>9}{'passes x':>10}")
    base = "plain"
    for k in a["step_us"]:
        print(f"{k:<20}{a['step_us'][k]:>9.1f}{a['solve_us'][k]:>10.1f}{a['passes_per_step'][k]:>13.0f}"
              f"{a['step_us'][k] / a['step_us'][base]:>8.2f}{a['solve_us'][k] / a['solve_us'][base]:>9.2f}"
              f"{a['passes_per_step'][k] / a['passes_per_step'][base]:>10.2f}")
    print("(target: adaptive step <= 0.60x plain, and tracking)")
    print("tracking (METRICS.md §3; 'robust': 5 perturbation seeds, 9 and 11 iterations), "
          "launches tracked, worst error/limit per launch:")
    for name in a["judged"]:
        for kind in ("metrics", "robust"):
            vs = [v[name][kind] for v in a["verdicts"]]
            print(f"  {name:<20}{kind:<8}{sum(v.tracks for v in vs)}/{len(vs)}  "
                  + " ".join(f"{_worst(v):.2f}" for v in vs))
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
