"""soft-step against box2d-lite on the 11-row pyramid and the bomb scenes (issue 4), measured as
docs/METRICS.md asks: the difference at several checkpoints beside box2d-lite's own
envelope (section 3), and only where both methods are stable (section 5).

Per scene, 20 s (1200 steps) of each rollout, all from the catalog scene:

    lite      box2d-lite as the scene sets it (10 iterations): the baseline
    lite9     box2d-lite with one iteration fewer    } box2d-lite's own envelope: the larger
    rounding  box2d-lite, positions moved by 1e-7 m  } of the two distances to `lite`
    lite11    box2d-lite with one iteration more (the two-sided envelope, reported beside)
    soft      soft-step with its defaults
    soft_fewer  soft-step with one substep fewer (soft-step's own solver sensitivity)

A method is *stable* on a scene when, over the 20 s, every number stays finite (`finite`), no
body ever moves faster (by its own kinetic energy, spin included) than the fastest start plus a
fall from the highest start to the lowest (plus 1 m) allows (`speed_bound`: the solver flung
nothing), every body ends on
the ground, not fallen off its edge or through it (`on_ground`), and at the end every body is
at rest (< 0.5 m/s, `at_rest`, METRICS.md section 5); on pyramid_11 also section 5's pyramid
criterion (`stack`: its top loses < 0.3 m of settled height and no box ever moves > 0.3 m
sideways). A bomb scene knocks its stack over on purpose, so `stack` does not apply there.

Pure engine: no learner import.
"""
import numpy as np

from engine.catalog import solver_scene
from bench.hard_cases import measure, run_case
from bench.tracking import ERROR_FLOOR, one_notch_fewer, one_notch_more, perturbed

STEPS = 1200                      # 20 s at 60 Hz, as section 5's criteria ask
CHECKPOINTS = (60, 180, 600, 1200)
LAUNCHES = (-50, -25, 0, 25, 50)  # launch x in tenths of a metre (the reference recordings' names)
SCENES = (("pyramid_11",) + tuple(f"bomb_box_{x}" for x in LAUNCHES)
          + tuple(f"bomb_stack_{x}" for x in LAUNCHES) + tuple(f"bomb_pyramid_{x}" for x in (-50, 0, 50)))
STABLE_CRITERIA = {"pyramid": ("finite", "stack", "at_rest"), "impact": ("finite", "at_rest")}


def category(name):
    return "impact" if name.startswith("bomb_") else "pyramid"


def variants(name, soft_options=None):
    """label -> scene of every rollout the comparison runs (see the module docstring);
    `soft_options` go into soft-step's solver block (its defaults where absent)."""
    lite = solver_scene(name, "box2d-lite")
    soft = solver_scene(name, "soft-step", soft_options)
    return {"lite": lite, "lite9": one_notch_fewer(lite), "rounding": perturbed(lite),
            "lite11": one_notch_more(lite), "soft": soft, "soft_fewer": one_notch_fewer(soft)}


def speed_bound(scene):
    """No body's energy speed (below) can exceed this without the solver adding energy: the
    fastest start plus a fall from the highest start to the lowest (with 1 m of slack)."""
    speeds = [np.sqrt(np.hypot(*b.velocity) ** 2 + b.angular_velocity ** 2 * _inertia_per_mass(b.size))
              for b in scene.bodies]
    heights = [b.position[1] for b in scene.bodies]
    fall = max(heights) - min(heights) + 1.0
    return float(np.sqrt(max(speeds) ** 2 + 2.0 * float(np.hypot(*scene.gravity)) * fall))


def _inertia_per_mass(size):
    return (size[0] ** 2 + size[1] ** 2) / 12.0  # a box's I / m


def energy_speeds(run):
    """(steps + 1, n): each body's speed of its own kinetic energy, sqrt(v^2 + w^2 I / m), so a
    body spinning after a glancing hit is not counted faster than its energy allows."""
    size = np.array([b.size for b in run.scene.bodies])
    radius = np.hypot(size[:, 0], size[:, 1]) / 2.0
    spin = (run.point_speed - run.speed) / radius  # point speed = |v| + |w| r (bench/hard_cases.py)
    return np.sqrt(run.speed ** 2 + spin ** 2 * _inertia_per_mass(size.T))


def ground_top(scene):
    """Height of the top face of the scene's ground (its widest static body, axis-aligned)."""
    ground = max((b for b in scene.bodies if b.mass is None), key=lambda b: b.size[0])
    return ground.position[1] + ground.size[1] / 2


def stable(run, name):
    """(stable, {criterion: passed}) of one rollout on a compared scene (module docstring)."""
    checks, _ = measure(run, "pyramid", wanted=STABLE_CRITERIA[category(name)])
    dynamic = np.array([b.mass is not None for b in run.scene.bodies])
    checks["speed_bound"] = bool(run.finite and energy_speeds(run).max() <= speed_bound(run.scene))
    # A body flung off the ground's edge (or through it) falls for ever: nothing to compare.
    checks["on_ground"] = bool(run.finite and run.pos[-1, dynamic, 1].min() >= ground_top(run.scene))
    return all(checks.values()), checks


def _distance(a, b, step):
    """Max body distance between two runs after `step` steps (inf once either went non-finite)."""
    if step >= a.pos.shape[0] or step >= b.pos.shape[0]:
        return float("inf")
    return float(np.hypot(*(a.pos[step] - b.pos[step]).T).max())


def _height_gap(a, b, step):
    if step >= a.pos.shape[0] or step >= b.pos.shape[0]:
        return float("inf")
    return float(np.abs(a.pos[step, :, 1] - b.pos[step, :, 1]).max())


def compare_scene(name, steps=STEPS, checkpoints=CHECKPOINTS, soft_options=None):
    """soft-step (with `soft_options`) against box2d-lite on one catalog scene.

    Returns {"scene", "lite_stable", "soft_stable", "both_stable", "checks": {label: criteria},
    "variants_stable": {rollout label: stable},
    "rows": [per checkpoint: step, diff (m, max body distance soft vs lite), dy (m, the largest
    height difference), iterations (lite vs lite9), rounding (lite vs 1e-7 m), envelope (the
    larger: METRICS.md section 3), lite11 (lite vs one iteration more), soft_envelope (soft vs
    one substep fewer), nearest (soft vs the closest of lite, lite9, lite11), within (diff <=
    max(0.05 m, envelope))]}.
    """
    dt = solver_scene(name, "box2d-lite").dt
    runs = {label: run_case(scene, steps * dt) for label, scene in variants(name, soft_options).items()}
    verdicts = {label: stable(run, name) for label, run in runs.items()}
    (lite_ok, lite_checks), (soft_ok, soft_checks) = verdicts["lite"], verdicts["soft"]
    rows = []
    for step in (c for c in checkpoints if c <= steps):
        d = {key: _distance(runs["lite"], runs[key], step) for key in ("soft", "lite9", "rounding", "lite11")}
        envelope = max(d["lite9"], d["rounding"])
        rows.append({"step": step, "diff": d["soft"], "dy": _height_gap(runs["lite"], runs["soft"], step),
                     "iterations": d["lite9"], "rounding": d["rounding"], "envelope": envelope,
                     "lite11": d["lite11"], "soft_envelope": _distance(runs["soft"], runs["soft_fewer"], step),
                     "nearest": min(_distance(runs["soft"], runs[key], step) for key in ("lite", "lite9", "lite11")),
                     "within": d["soft"] <= max(ERROR_FLOOR, envelope)})
    return {"scene": name, "lite_stable": lite_ok, "soft_stable": soft_ok, "both_stable": lite_ok and soft_ok,
            "checks": {"box2d-lite": lite_checks, "soft-step": soft_checks},
            "variants_stable": {label: ok for label, (ok, _) in verdicts.items()}, "rows": rows}
