"""`hybrid-impulse bench speed-vs-error`: time per step against error, per scene family.

For each scene family (the seed paper's scenarios 1, 2 and 3 on held-out launches, and one hard
case) every configuration below is measured side by side in one run:

  analytic    box2d-lite with 1, 2, 4 and 10 iterations; adaptive iterations ("convergence
              freeze", LEARNING-NOTES.md: 2 passes for all, then only the arbiters whose
              increment exceeds 0.1 x the tolerance), up to 10 and up to 100 passes; the
              certified solve (`"certify": true`, at most 1000 passes a step), and its passes
              capped at 10 and 30
  soft-step   1, 2, 4 and 8 substeps
  learned     the model's impulses for every arbiter (one row per available model)
  hybrid      the gate at 0.25, 1 and 4 times the model's calibrated thresholds (its
              uncertainty threshold and its velocity cap, both: either alone saturates)
  warm-start  the model's impulses followed by 1 or 2 analytic passes

Each is measured against a converged reference of its own method (box2d-lite: the certified
solve at a cap of 5000 passes; soft-step: 16 substeps), with METRICS.md's definitions implemented in learner/metrics.py and
bench/tracking.py: §1 prediction rate and §2 one-step velocity error (whole-step teacher
forcing, `metrics.teacher_forced_steps`), §3 rollout tracking beside the chaos envelope, §4
microseconds per step (every configuration of a family in turns, median of the repeats after a
warm-up, one thread). The stability table of `hybrid-impulse bench stability` goes in the same
report.

    hybrid-impulse bench speed-vs-error --quick --out /tmp/report
    hybrid-impulse bench speed-vs-error --out docs/report        # the committed report

Writes speed_vs_error.json, speed_vs_error.md and speed_vs_error.png to --out.
"""
import os

# METRICS.md §4: one thread for NumPy's BLAS (before NumPy loads) and for torch.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Callable, Optional  # noqa: E402

import numpy as np  # noqa: E402

from engine import World  # noqa: E402
from engine.catalog import scene_dict  # noqa: E402
from engine.progress import progress  # noqa: E402
from engine.scene import scene_from_dict  # noqa: E402
from engine.solvers.adaptive import PROTOTYPE, AdaptiveSolver  # noqa: E402
from engine.solvers.box2d_lite import Box2DLiteSolver  # noqa: E402
from bench.hard_cases import SUITE  # noqa: E402
from bench.teacher_forcing import (merge_teacher_forced, reference_rollouts, rollout_verdict,  # noqa: E402
                             summarise_teacher_forced, teacher_forced_steps)
from learner.factory import make_solver  # noqa: E402
from learner.sweeps import heldout_launches  # noqa: E402

SOLVER_KINDS = ("analytic", "soft-step", "learned", "hybrid", "warm-start")
LEARNED_KINDS = ("learned", "hybrid", "warm-start")
# box2d-lite's reference is the certified solve at a high cap: 100 plain passes fall short of the
# certificate in bombed pyramids (docs/notes/2026-12-25-certified-solve.md); velocities, nearly
# unique where impulses are not, are the report's error.
REFERENCE_CAP = 5000
REFERENCE_SUBSTEPS = 16
ADAPTIVE_MAX = 100
REFERENCE = (f"the same method converged: box2d-lite certified (at most {REFERENCE_CAP} passes a step), "
             f"soft-step with {REFERENCE_SUBSTEPS} substeps")
REFERENCE_OF = {"box2d-lite": f"box2d-lite certified, cap {REFERENCE_CAP}",
                "soft-step": f"soft-step {REFERENCE_SUBSTEPS} sub"}
BASELINE = "box2d-lite 10 it"  # the configuration speed ratios are quoted against
ITERATIONS = (1, 2, 4, 10)
CERTIFIED_CAPS = (10, 30)
SUBSTEPS = (1, 2, 4, 8)
GATE_FACTORS = (0.25, 1.0, 4.0)
WARM_START_ITERATIONS = (1, 2)
# family -> (scene name for the tables, what it is)
FAMILIES = {
    "scenario1": ("bomb_box", "seed paper scenario 1: the bomb into one box"),
    "scenario2": ("bomb_stack", "seed paper scenario 2: the bomb into a stack of 10"),
    "scenario3": ("bomb_pyramid", "seed paper scenario 3: the bomb into the 11-row pyramid"),
    "hard": (None, "a hard case of the stability suite"),
}
DEFAULT_HARD_CASE = "tall_stack_20"
QUICK_STABILITY_CASES = ("tall_stack_20", "heavy_on_light_100", "bullet_100", "overlap_25", "pyramid_20")


@dataclass(frozen=True)
class Settings:
    families: tuple = tuple(FAMILIES)
    launches: int = 5          # held-out launches per seed-paper family
    steps: int = 180           # steps per launch (teacher forcing, rollouts, timing)
    repeats: int = 7           # timing repeats after the warm-up (METRICS.md §4: at least 5)
    timing_launches: int = 3   # launches per family the timing runs over
    hard_case: str = DEFAULT_HARD_CASE
    stability_cases: Optional[tuple] = None  # None: the whole suite; () none
    stability_seconds: float = 20.0
    quick: bool = False

    @classmethod
    def quick_run(cls, **changes):
        base = cls(launches=1, steps=120, repeats=5, timing_launches=1,
                   stability_cases=QUICK_STABILITY_CASES, quick=True)
        return dataclasses.replace(base, **changes)


@dataclass(frozen=True)
class Config:
    """One row of a family: how to build its scene (from a launch's scene dict) and solver."""

    label: str
    solver: str                         # one of SOLVER_KINDS
    method: str                         # the method, hence the reference it is measured against
    scene_options: dict                 # "solver" block of the scene
    make: Optional[Callable] = None     # scene -> solver (None: the method's own analytic solve)
    model: Optional[str] = None         # model version, for learned kinds

    def scene(self, data):
        data = dict(data)
        data["solver"] = {"method": self.method, **self.scene_options}
        return scene_from_dict(data)


def reference_scene(method, data):
    """The converged reference of `method` for a launch's scene dict."""
    data = dict(data)
    if method == "box2d-lite":
        data["solver"] = {"method": "box2d-lite", "certify": True, "max_iterations": REFERENCE_CAP}
    else:
        data["solver"] = {"method": method, "substeps": REFERENCE_SUBSTEPS}
    return scene_from_dict(data)


def _fixed(k):
    return lambda scene: Box2DLiteSolver(iterations=k)


def _adaptive(max_iterations):
    # The "convergence freeze" prototype's settings (not the solver's defaults).
    return lambda scene: AdaptiveSolver(max_iterations=max_iterations, **PROTOTYPE)


def _learned(kind, model, **options):
    return lambda scene: make_solver(kind, scene, model, **options)


def configurations(models):
    """Every configuration of the report; `models`: the models to measure (any methods)."""
    out = [Config(f"box2d-lite {k} it", "analytic", "box2d-lite", {}, _fixed(k)) for k in ITERATIONS]
    out.append(Config("adaptive 2-10 it", "analytic", "box2d-lite", {}, _adaptive(None)))
    out.append(Config("adaptive 2-100 it", "analytic", "box2d-lite", {}, _adaptive(ADAPTIVE_MAX)))
    # The certified solve's passes, capped: a cheaper way to a given error than more plain passes.
    out += [Config(f"certified cap {cap}", "analytic", "box2d-lite", {"certify": True, "max_iterations": cap})
            for cap in CERTIFIED_CAPS]
    out.append(Config("certified", "analytic", "box2d-lite", {"certify": True}))
    out += [Config(f"soft-step {n} sub", "soft-step", "soft-step", {"substeps": n}) for n in SUBSTEPS]
    for model in models:
        tag = "" if model.method == "box2d-lite" else f" ({model.method})"
        version = model.version
        out.append(Config(f"learned{tag}", "learned", model.method, {}, _learned("learned", model), version))
        for factor in GATE_FACTORS:
            gate = {"threshold": factor * model.threshold}
            if getattr(model, "velocity_cap", None) is not None:
                gate["velocity_cap"] = factor * model.velocity_cap
            out.append(Config(f"hybrid gate x{factor:g}{tag}", "hybrid", model.method, {},
                              _learned("hybrid", model, **gate), version))
        if model.method == "box2d-lite":
            for n in WARM_START_ITERATIONS:
                out.append(Config(f"warm-start +{n} it", "warm-start", model.method, {},
                                  _learned("warm-start", model, iterations=n), version))
    return out


def family_launches(family, settings):
    """[(label, scene dict)] of a family: held-out launches, or the hard case's scene."""
    if family == "hard":
        case = next((c for c in SUITE if c.label == settings.hard_case), None)
        if case is None:
            raise ValueError(f"unknown hard case {settings.hard_case!r} (known: {', '.join(c.label for c in SUITE)})")
        return [(case.label, scene_dict(case.name, case.params or None))]
    return [(launch.label, scene_dict(launch.scene, dict(launch.params) or None))
            for launch in heldout_launches(family, settings.launches)]


def family_scene(family, settings):
    return settings.hard_case if family == "hard" else FAMILIES[family][0]


# ---------------------------------------------------------------------- measuring


def _try_build(config, scene):
    try:
        return config.make(scene) if config.make is not None else None, None
    except (ValueError, KeyError, TypeError) as error:  # a model that cannot drive this scene or method
        return None, str(error)


def measure_family(family, configs, settings, show_progress=True):
    """Rows of one family (without the Pareto flags) and the family's notes."""
    launches = family_launches(family, settings)
    usable, skipped = [], []
    for config in configs:
        _, why = _try_build(config, config.scene(launches[0][1]))
        (skipped.append({"config": config.label, "reason": why}) if why else usable.append(config))
    methods = sorted({c.method for c in usable})
    totals = {method: {} for method in methods}
    verdicts = {c.label: [] for c in usable}
    for label, data in progress(launches, desc=f"{family} §1-3", enabled=show_progress):
        for method in methods:
            ref = reference_scene(method, data)
            chosen = [c for c in usable if c.method == method]
            built = {c.label: (c.scene(data), _try_build(c, c.scene(data))[0]) for c in chosen}
            # §1 compares impulses only where both sides solve the same step: the soft-step
            # impulses of another substep count are impulses over another interval.
            acc = teacher_forced_steps(ref, built, settings.steps, compare_impulses=method == "box2d-lite")
            merge_teacher_forced(totals[method], acc)
            reference = reference_rollouts(ref, settings.steps)
            for c in chosen:
                scene = c.scene(data)
                verdicts[c.label].append(rollout_verdict(scene, _try_build(c, scene)[0], settings.steps, reference))
    timing, reference_times = time_family(usable, launches[:max(1, settings.timing_launches)], methods, settings)
    summary = {}
    for method in methods:
        summary.update(summarise_teacher_forced(totals[method]))
    rows = []
    for c in usable:
        s = summary[c.label]
        marks = [v["checkpoints"][-1] for v in verdicts[c.label] if v["checkpoints"]]
        hybrid = s.get("hybrid", {})
        rows.append({
            "scene": family_scene(family, settings), "family": family, "solver": c.solver, "config": c.label,
            "method": c.method, "model": c.model, "reference": REFERENCE_OF.get(c.method),
            "us_per_step": timing[c.label]["us"], "speed_ratio": timing[c.label]["ratio"],
            "error": s["one_step"]["dv_rms"], "error_max": s["one_step"]["dv_max"],
            "error_w": s["one_step"]["dw_rms"],
            "prediction_rate": s["prediction_rate"] if c.method == "box2d-lite" else None,
            "deferral": (hybrid.get("deferral_rate", 0.0) if c.solver == "hybrid"
                         else 0.0 if c.solver in ("learned", "warm-start") else None),
            "acceptance_precision": hybrid.get("acceptance_precision") if c.solver == "hybrid" else None,
            "tracks": sum(v["tracks"] for v in verdicts[c.label]),
            "rollouts": len(verdicts[c.label]),
            "exploded": sum(v["exploded"] for v in verdicts[c.label]),
            "rollout_error": max(m["error"] for m in marks) if marks else None,
            "rollout_step": marks[0]["step"] if marks else None,
            "envelope": max(m["envelope"] for m in marks) if marks else None,
        })
    notes = {"launches": [label for label, _ in launches], "skipped": skipped,
             "timing_launches": [label for label, _ in launches[:max(1, settings.timing_launches)]],
             "reference_us_per_step": reference_times}
    return rows, notes


def _one_thread_torch():
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def time_family(configs, launches, methods, settings):
    """METRICS.md §4: us/step of every configuration (and the references), side by side.

    Each repeat steps every configuration's worlds in turn, `steps` steps from each launch's
    start; a first round is the warm-up (JIT compilation, model loading). Per configuration:
    the median over the repeats, and the median of its per-repeat ratio to BASELINE (a busy
    machine slows one repeat's configurations alike, so the ratio is the steadier number).
    """
    _one_thread_torch()
    worlds = {}
    for c in configs:
        worlds[c.label] = [World(scene, solver=_try_build(c, scene)[0])
                           for scene in (c.scene(data) for _, data in launches)]
    for method in methods:
        worlds[f"reference {method}"] = [World(reference_scene(method, data)) for _, data in launches]
    samples = {name: [] for name in worlds}
    for repeat in range(settings.repeats + 1):
        for name, group in worlds.items():
            elapsed = 0.0
            for world in group:
                world.reset()
                start = time.perf_counter()
                world.step(settings.steps)
                elapsed += time.perf_counter() - start
            if repeat:  # round 0 is the warm-up
                samples[name].append(elapsed / (settings.steps * len(group)) * 1e6)
    base = np.array(samples.get(BASELINE) or samples[next(iter(samples))])
    timing = {name: {"us": float(np.median(s)), "ratio": float(np.median(np.array(s) / base))}
              for name, s in samples.items()}
    reference_times = {name.split(" ", 1)[1]: timing.pop(name)["us"] for name in list(timing)
                       if name.startswith("reference ")}
    return timing, reference_times


# ------------------------------------------------------------------------ Pareto


# Errors within this relative margin are the same error: a hybrid that defers nearly every
# arbiter lands within rounding of the analytic method it defers to, and must not count as
# "more accurate" (and so on the front) by a few parts in a billion.
ERROR_TIE = 1e-3


def _no_worse(e, than):
    return e <= than * (1.0 + ERROR_TIE)


def _better(e, than):
    return e < than * (1.0 - ERROR_TIE)


def _dominates_point(a, b):
    """(time, error) a dominates b: no slower, no less accurate, strictly better in one."""
    return a[0] <= b[0] and _no_worse(a[1], b[1]) and (a[0] < b[0] or _better(a[1], b[1]))


def pareto_front(points):
    """Indices of the (time, error) points no other point dominates, fastest first.

    A point is dominated when another is no slower and no less accurate (errors within
    ERROR_TIE are equal) and strictly better in one of the two. Points with a missing or
    non-finite coordinate are never on the front.
    """
    valid = [i for i, (t, e) in enumerate(points)
             if t is not None and e is not None and np.isfinite(t) and np.isfinite(e)]
    front = []
    for i in valid:
        dominated = any(_dominates_point(points[j], points[i]) for j in valid if j != i)
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: (points[i][0], points[i][1]))


def mark_pareto(rows):
    """Set rows' "pareto" flag (in place) per scene family and method: a method's rows share one
    reference (its converged self), so only they are comparable. Returns {scene: {method: front}}."""
    fronts = {}
    for scene, method in dict.fromkeys((r["scene"], r["method"]) for r in rows):
        group = [r for r in rows if r["scene"] == scene and r["method"] == method]
        front = pareto_front([(r["us_per_step"], r["error"]) for r in group])
        for k, r in enumerate(group):
            r["pareto"] = k in front
        fronts.setdefault(scene, {})[method] = [group[k]["config"] for k in front]
    return fronts


# ------------------------------------------------------------------ the findings


def _dominates(a, b):
    return _dominates_point((a["us_per_step"], a["error"]), (b["us_per_step"], b["error"]))


def _pct(x):
    return "-" if x is None else f"{100 * x:.1f} %"


def _g(x, digits=3):
    return "-" if x is None else f"{x:.{digits}g}"


def findings(rows):
    """Plain-words statements computed from the rows: where learned kinds win and lose."""
    lines = []
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    winning = []
    for scene in scenes:
        group = [r for r in rows if r["scene"] == scene]
        learned = [r for r in group if r["solver"] in LEARNED_KINDS]
        if not learned:
            lines.append(f"- **{scene}**: no learned configuration could run here.")
            continue
        # Only rows measured against the same reference compare: a learned row's own method.
        analytic_of = {m: [r for r in group if r["solver"] in ("analytic", "soft-step") and r["method"] == m]
                       for m in dict.fromkeys(r["method"] for r in learned)}
        on_front = [r for r in learned if r.get("pareto")]
        if on_front:
            winning.append(scene)
        parts = []
        for r in sorted(learned, key=lambda r: r["us_per_step"]):
            analytic = analytic_of[r["method"]]
            beats = [a for a in analytic if _dominates(r, a)]
            beaten = [a for a in analytic if _dominates(a, r)]
            text = f"{r['config']} ({r['us_per_step']:.0f} us/step, error {_g(r['error'])} m/s"
            if r["solver"] == "hybrid":
                text += f", {_pct(r['deferral'])} deferred"
            text += ")"
            if beats:
                text += " wins: faster and more accurate than " + ", ".join(a["config"] for a in beats)
            elif beaten:
                text += " loses: " + ", ".join(a["config"] for a in beaten) + \
                    (" are" if len(beaten) > 1 else " is") + " faster and more accurate"
            else:
                faster = [a for a in analytic if a["us_per_step"] < r["us_per_step"]]
                text += " trades: no analytic configuration is both faster and more accurate" + (
                    ", the faster ones (" + ", ".join(a["config"] for a in faster) + ") are less accurate"
                    if faster else "; it is faster than all of them")
                if not r.get("pareto"):
                    text += " (another learned configuration dominates it)"
            parts.append(text)
        head = f"- **{scene}**: " + ("learned configurations on the Pareto front: "
                                      + ", ".join(r["config"] for r in on_front) if on_front
                                      else "no learned configuration is on the Pareto front")
        for method, analytic in analytic_of.items():
            if analytic:
                best = min(analytic, key=lambda r: (r["error"], r["us_per_step"]))
                head += f"; the most accurate analytic {method} configuration is {best['config']} " \
                        f"(error {_g(best['error'])} m/s at {best['us_per_step']:.0f} us/step)"
        freeze = next((a for a in analytic_of.get("box2d-lite", []) if a["config"] == "adaptive 2-10 it"), None)
        if freeze is not None:
            better = [r["config"] for r in learned if r["method"] == "box2d-lite" and _dominates(r, freeze)]
            head += "; against the convergence-freeze baseline (adaptive 2-10 it): " + (
                ", ".join(better) + (" beat it" if len(better) > 1 else " beats it") if better
                else "no learned configuration beats it")
        lines.append(head + ".")
        lines += [f"  - {p}." for p in parts]
    n = len(winning)
    summary = (f"Learned or hybrid configurations are on the Pareto front of {n} of {len(scenes)} scene "
               f"families ({', '.join(winning) if winning else 'none'}); the goal is at least two.")
    return [summary, ""] + lines


# ------------------------------------------------------------------------ outputs


def markdown(result):
    rows = result["rows"]
    out = ["# Speed against error", "",
           f"Made by `{result['command']}` in {result['wall_s']:.0f} s "
           f"({'quick run' if result['settings']['quick'] else 'full run'}). "
           f"Error: RMS one-step velocity error |dv| (m/s, METRICS.md §2) against {result['reference']}. "
           f"Times: median us/step of {result['settings']['repeats']} repeats, every configuration of a "
           f"family in turns, one thread; `x {BASELINE}` is the median per-repeat ratio (quote these, "
           "not the absolute times: the machine is shared).", "",
           "Models: " + (", ".join(f"`{m['version']}` ({m['method']}, K = {m['k_iterations']}, "
                                   f"calibrated gate threshold {m['threshold']:.3g}, velocity cap {_g(m['velocity_cap'])} m/s; "
                                   "`hybrid gate xF` scales both by F)" for m in result["models"])
                         or "none (no learned rows)"), "",
           "![speed against error](speed_vs_error.png)", "", "## Findings", ""]
    out += findings(rows)
    out += ["", "## Measurements", ""]
    for scene, notes in result["families"].items():
        out += [f"### {scene}: {notes['what']}", "",
                f"Launches: {', '.join(notes['launches'])}; {result['settings']['steps']} steps each "
                f"(timed on {', '.join(notes['timing_launches'])}). References: " +
                ", ".join(f"{m} {us:.0f} us/step" for m, us in notes["reference_us_per_step"].items()) + ".", "",
                "| config | solver | us/step | x " + BASELINE + " | error m/s | max m/s | pred. rate "
                "| deferred | tracks | rollout err m (envelope) | Pareto |",
                "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|:---:|"]
        for r in (r for r in rows if r["scene"] == scene):
            rollout = "-" if r["rollout_error"] is None else \
                f"{_g(r['rollout_error'])} ({_g(r['envelope'])}) @ {r['rollout_step']}"
            out.append(f"| {r['config']} | {r['solver']} | {r['us_per_step']:.0f} | {r['speed_ratio']:.2f} "
                       f"| {_g(r['error'])} | {_g(r['error_max'])} | {_pct(r['prediction_rate'])} "
                       f"| {_pct(r['deferral'])} | {r['tracks']}/{r['rollouts']} | {rollout} "
                       f"| {'*' if r['pareto'] else ''} |")
        for s in notes["skipped"]:
            out.append(f"\nSkipped {s['config']}: {s['reason']}")
        out.append("")
    out += ["Prediction rate: METRICS.md §1 against the reference's impulses (box2d-lite only: soft-step "
            "impulses of another substep count are impulses over another interval). Tracks: rollouts "
            "within max(0.05 m, envelope) of the reference's at every checkpoint, energy bounded "
            "(METRICS.md §3; the envelope is the reference's own: 1e-7 m perturbation, one notch fewer).", ""]
    out += stability_markdown(result["stability"])
    return "\n".join(out) + "\n"


def stability_markdown(stability):
    if stability is None:
        return []
    from bench.hard_cases import CRITERIA

    out = ["## Stability (`hybrid-impulse bench stability`)", "",
           f"{stability['seconds']:g} s of simulated time per case"
           + (f", the quick subset ({len(stability['cases'])} cases)" if stability["subset"] else ", the whole suite")
           + " (METRICS.md §5).", "",
           "| case | method | " + " | ".join(CRITERIA) + " | max pen m | h lost m | peak m/s | final m/s |",
           "|---|---|" + "---|" * len(CRITERIA) + "---:|---:|---:|---:|"]
    for row in stability["rows"]:
        cells = ["-" if row["checks"].get(c) is None else ("pass" if row["checks"][c] else "**FAIL**")
                 for c in CRITERIA]
        m = row["measures"]
        out.append(f"| {row['case']} | {row['method']} | " + " | ".join(cells)
                   + f" | {m['max_penetration']:.4f} | {m['height_lost']:.3f} | {m['peak_speed']:.2f} "
                     f"| {m['final_speed']:.3f} |")
    out.append("")
    for method, (ok, n) in stability["passed"].items():
        out.append(f"- {method}: {ok} of {n} hard cases pass")
    return out + [""]


MARKERS = {"analytic": ("o", "tab:blue"), "soft-step": ("s", "tab:green"), "learned": ("^", "tab:red"),
           "hybrid": ("D", "tab:purple"), "warm-start": ("v", "tab:orange")}


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    cols = 2 if len(scenes) > 1 else 1
    nrows = (len(scenes) + cols - 1) // cols
    fig, axes = plt.subplots(nrows, cols, figsize=(6.5 * cols, 4.8 * nrows), squeeze=False)
    positive = [r["error"] for r in rows if r["error"] and np.isfinite(r["error"])]
    floor = min(positive) / 3 if positive else 1e-12
    for ax, scene in zip(axes.flat, scenes):
        group = [r for r in rows if r["scene"] == scene]
        for kind in SOLVER_KINDS:
            pts = [r for r in group if r["solver"] == kind]
            if pts:
                marker, color = MARKERS[kind]
                ax.scatter([r["us_per_step"] for r in pts], [max(r["error"], floor) for r in pts],
                           marker=marker, color=color, label=kind, zorder=3)
        for method in dict.fromkeys(r["method"] for r in group):
            front = sorted((r for r in group if r["pareto"] and r["method"] == method), key=lambda r: r["us_per_step"])
            if front:
                ax.step([r["us_per_step"] for r in front], [max(r["error"], floor) for r in front], where="post",
                        color="black", linestyle="-" if method == "box2d-lite" else "--", linewidth=1, zorder=2,
                        label=f"Pareto front ({method})")
                ax.scatter([r["us_per_step"] for r in front], [max(r["error"], floor) for r in front], s=140,
                           facecolors="none", edgecolors="black", zorder=4)
        for r in group:
            ax.annotate(r["config"], (r["us_per_step"], max(r["error"], floor)), fontsize=6,
                        xytext=(3, 3), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("microseconds per step")
        ax.set_ylabel("RMS one-step |dv| vs the converged method (m/s)")
        ax.set_title(scene)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(scenes):]:
        ax.set_visible(False)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# -------------------------------------------------------------------------- run


def available_models(paths=None):
    """The models to measure: those at `paths`, or the shipped default of every method."""
    from learner.defaults import default_model_dir, shipped_methods
    from learner.model import load_model

    if paths:
        return [load_model(Path(p)) for p in paths]
    return [load_model(default_model_dir(method)) for method in shipped_methods()]


def stability_table(settings, show_progress=True):
    if settings.stability_cases is not None and len(settings.stability_cases) == 0:
        return None
    from bench.stability_table import table_rows

    if settings.stability_cases is None:
        cases = SUITE
    else:
        unknown = set(settings.stability_cases) - {c.label for c in SUITE}
        if unknown:
            raise ValueError(f"unknown stability case(s) {', '.join(sorted(unknown))}")
        cases = [c for c in SUITE if c.label in settings.stability_cases]
    rows = []
    for row in progress(table_rows(cases, settings.stability_seconds), desc="stability",
                        total=None, enabled=show_progress):
        rows.append({k: row[k] for k in ("case", "category", "method", "checks", "passed", "measures", "wall_s")})
    passed = {}
    for row in rows:
        ok, n = passed.get(row["method"], (0, 0))
        passed[row["method"]] = (ok + int(row["passed"]), n + 1)
    return {"seconds": settings.stability_seconds, "subset": settings.stability_cases is not None,
            "cases": [c.label for c in cases], "rows": rows, "passed": passed}


def build_report(settings, models, command="hybrid-impulse bench speed-vs-error", show_progress=True):
    """Measure everything; returns the JSON document (rows with Pareto flags)."""
    started = time.perf_counter()
    configs = configurations(models)
    rows, families = [], {}
    for family in settings.families:
        if family not in FAMILIES:
            raise ValueError(f"unknown family {family!r} (known: {', '.join(FAMILIES)})")
        family_rows, notes = measure_family(family, configs, settings, show_progress)
        scene = family_scene(family, settings)
        notes["family"] = family
        notes["what"] = FAMILIES[family][1] + (f" ({scene})" if family == "hard" else "")
        rows += family_rows
        families[scene] = notes
    fronts = mark_pareto(rows)
    for scene, front in fronts.items():
        families[scene]["pareto"] = front
    stability = stability_table(settings, show_progress)
    return {
        "reference": REFERENCE, "command": command, "settings": dataclasses.asdict(settings),
        "models": [{"version": m.version, "method": m.method, "k_iterations": m.spec.k_iterations,
                    "threshold": float(m.threshold),
                    "velocity_cap": getattr(m, "velocity_cap", None)} for m in models],
        "families": families, "rows": rows, "stability": stability,
        "wall_s": time.perf_counter() - started,
    }


def write_report(result, out):
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "speed_vs_error.json").write_text(json.dumps(result, indent=1, default=_json_default) + "\n")
    plot(result["rows"], out / "speed_vs_error.png")
    (out / "speed_vs_error.md").write_text(markdown(result))
    return out


def _json_default(value):
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def add_arguments(parser):
    parser.add_argument("--out", required=True, help="directory for speed_vs_error.json / .md / .png")
    parser.add_argument("--quick", action="store_true",
                        help="1 launch per family, 120 steps, 5 repeats, a subset of the stability suite")
    parser.add_argument("--model", action="append", default=None,
                        help="a model directory to measure (repeatable; default: every shipped model)")
    parser.add_argument("--families", nargs="*", default=None, help=f"scene families (default: {' '.join(FAMILIES)})")
    parser.add_argument("--hard-case", default=DEFAULT_HARD_CASE, help="the hard case of the stability suite to use")
    parser.add_argument("--launches", type=int, default=None, help="held-out launches per seed-paper family")
    parser.add_argument("--steps", type=int, default=None, help="steps per launch")
    parser.add_argument("--repeats", type=int, default=None, help="timing repeats after the warm-up")
    parser.add_argument("--no-stability", action="store_true", help="leave the stability table out")
    parser.add_argument("--no-progress", action="store_true")


def run(args):
    settings = Settings.quick_run() if args.quick else Settings()
    changes = {"hard_case": args.hard_case}
    for name in ("launches", "steps", "repeats"):
        value = getattr(args, name)
        if value is not None:
            if value < 1:
                print(f"--{name}: must be at least 1", file=sys.stderr)
                return 2
            changes[name] = value
    if args.families:
        changes["families"] = tuple(args.families)
    if args.no_stability:
        changes["stability_cases"] = ()
    settings = dataclasses.replace(settings, **changes)
    command = "hybrid-impulse bench speed-vs-error" + (" --quick" if args.quick else "") + f" --out {args.out}"
    try:
        result = build_report(settings, available_models(args.model), command, not args.no_progress)
    except ValueError as error:
        print(error, file=sys.stderr)
        return 2
    out = write_report(result, args.out)
    for line in findings(result["rows"]):
        print(line)
    print(f"\nwrote {out / 'speed_vs_error.json'}, .md and .png in {result['wall_s']:.0f} s")
    return 0
