"""Measure a model on held-out launches (`hybrid-impulse evaluate`), by METRICS.md.

Per scene family, on launches no training sweep contains (learner/sweeps.py):
  §1  prediction rate of the warm-start-only baseline, of K analytic iterations alone, of the
      learned solver and of the hybrid; the hybrid's acceptance precision and deferral rate
      by reason (teacher-forced: every solver gets the analytic trajectory's pre-solve state);
  §2  one-step velocity error (max and RMS of |dv|, |dw|) of each;
  §3  free rollouts of the hybrid and the learned solver against the analytic one, beside
      the chaos envelope: tracks / explodes;
  §4  microseconds per step of analytic, hybrid and learned side by side (median of repeats
      after a warm-up, one thread).

    hybrid-impulse evaluate                       # the shipped default model
    hybrid-impulse evaluate --model DIR --launches 6 --out eval.json
"""
import os

# METRICS.md §4: one thread for NumPy's BLAS (must be set before NumPy loads).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from engine import World, load_scene  # noqa: E402
from engine.progress import progress  # noqa: E402
from engine.solvers.adaptive import AdaptiveSolver  # noqa: E402
from engine.solvers.box2d_lite import Box2DLiteSolver  # noqa: E402
from bench.teacher_forcing import (WarmStartOnly, merge_teacher_forced, reference_rollouts,  # noqa: E402
                             rollout_verdict, summarise_teacher_forced, teacher_forced)
from learner.model import load_model  # noqa: E402
from learner.factory import make_solver  # noqa: E402
from learner.sweeps import heldout_launches  # noqa: E402

DEFAULT_FAMILIES = ("scenario1", "scenario2", "scenario3")


def model_teacher_iterations(model):
    """The passes the model's labels came from (None: the scene's own)."""
    return model.info.get("data", {}).get("recipe", {}).get("teacher_iterations")


def evaluate_family(model, family, launches, steps, rollouts, seed=0, show_progress=True,
                    teacher_iterations=None, hybrid=None):
    """`teacher_iterations`: judge §1-2 against that many passes (a converged teacher); the
    scene's own analytic solve is then one more solver under test. `hybrid`: options of the
    hybrid solver (e.g. {"hops": 1})."""
    hybrid = hybrid or {}
    chosen = heldout_launches(family, launches, seed)
    totals = {}
    k = model.spec.k_iterations
    for launch in progress(chosen, desc=f"{family} §1-2", enabled=show_progress):
        scene = launch.build()
        solvers = {"warm_start": WarmStartOnly(), f"analytic_{k}_iterations": Box2DLiteSolver(iterations=k)}
        teacher = None
        if teacher_iterations is not None and teacher_iterations != scene.iterations:
            teacher = Box2DLiteSolver(iterations=teacher_iterations)
            solvers[f"analytic_{scene.iterations}_iterations"] = Box2DLiteSolver()
            solvers["analytic_adaptive"] = AdaptiveSolver()
        solvers.update({"learned": make_solver("learned", scene, model),
                        "learned_1_member": make_solver("learned", scene, model, members=1),
                        "hybrid": make_solver("hybrid", scene, model, **hybrid)})
        merge_teacher_forced(totals, teacher_forced(scene, solvers, steps, teacher))
    report = {"launches": [l.label for l in chosen], "steps": steps,
              "teacher_forced": summarise_teacher_forced(totals), "rollouts": []}
    for launch in progress(chosen[:rollouts], desc=f"{family} §3", enabled=show_progress):
        scene = launch.build()
        reference = reference_rollouts(scene, steps)
        entry = {"launch": launch.label}
        for kind in ("hybrid", "learned"):
            options = hybrid if kind == "hybrid" else {}
            entry[kind] = rollout_verdict(scene, make_solver(kind, scene, model, **options), steps, reference)
        report["rollouts"].append(entry)
    return report


def time_steps(scene, solver, steps, repeats):
    """Median microseconds per step over `repeats` runs of `steps` steps from the start."""
    world = World(scene, solver=solver)
    world.step(min(steps, 5))  # warm-up: JIT compilation, first allocations
    samples = []
    for _ in range(repeats):
        world.reset()
        started = time.perf_counter()
        world.step(steps)
        samples.append((time.perf_counter() - started) / steps * 1e6)
    return float(np.median(samples))


def speed(model, scenes, steps, repeats):
    out = {}
    for name, scene in scenes.items():
        row = {}
        solvers = {kind: make_solver(kind, scene, model) for kind in ("analytic", "hybrid", "learned")}
        solvers["learned_1_member"] = make_solver("learned", scene, model, members=1)
        solvers["analytic_adaptive"] = AdaptiveSolver()
        for kind, solver in solvers.items():
            row[kind] = time_steps(scene, solver, steps, repeats)
        for kind in ("hybrid", "learned", "learned_1_member", "analytic_adaptive"):
            row[f"{kind}_ratio"] = row[kind] / row["analytic"]
        out[name] = row
    return out


def _pct(x):
    return "   -  " if x is None else f"{100 * x:5.1f}%"


def print_report(result):
    teacher = result["teacher_iterations"]
    teacher = f"{teacher} iterations" if teacher else "the scene's own iterations"
    print(f"model {result['model']['version']} (method {result['model']['method']}, "
          f"K = {result['model']['k_iterations']}, target precision {result['model']['target_precision']}); "
          f"teacher: {teacher}")
    for family, rep in result["families"].items():
        print(f"\n{family}: {len(rep['launches'])} held-out launches x {rep['steps']} steps")
        print(f"  {'solver':<22}{'arbiters':>9}{'pred.rate':>10}{'dv max':>9}{'dv rms':>9}{'dw max':>9}"
              f"{'accepted':>9}{'precision':>10}{'deferred':>9}  reasons")
        for name, m in rep["teacher_forced"].items():
            h = m.get("hybrid", {})
            reasons = ", ".join(f"{k} {v}" for k, v in h.get("deferral_reasons", {}).items() if v)
            one = m["one_step"]
            print(f"  {name:<22}{m['arbiters']:>9}{_pct(m['prediction_rate']):>10}{one['dv_max']:>9.3g}"
                  f"{one['dv_rms']:>9.3g}{one['dw_max']:>9.3g}{h.get('accepted', ''):>9}"
                  f"{_pct(h.get('acceptance_precision')) if h else '':>10}"
                  f"{_pct(h.get('deferral_rate')) if h else '':>9}  {reasons}")
        for entry in rep["rollouts"]:
            for kind in ("hybrid", "learned"):
                t = entry[kind]
                marks = " ".join(f"{c['step']}:{c['error']:.3g}/{c['envelope']:.3g}" for c in t["checkpoints"])
                verdict = "tracks" if t["tracks"] else ("EXPLODES" if t["exploded"] else "misses")
                print(f"  rollout {entry['launch']:<28} {kind:<8} {verdict:<8} error/envelope {marks}")
    print("\nmicroseconds per step (median; ratios against analytic, same process):")
    for name, row in result["speed"].items():
        print(f"  {name:<28} analytic {row['analytic']:8.1f}  hybrid {row['hybrid']:8.1f} "
              f"({row['hybrid_ratio']:.2f}x)  learned {row['learned']:8.1f} ({row['learned_ratio']:.2f}x)"
              f"  learned, 1 member {row['learned_1_member']:8.1f} ({row['learned_1_member_ratio']:.2f}x)"
              f"  adaptive {row['analytic_adaptive']:8.1f} ({row['analytic_adaptive_ratio']:.2f}x)")


def add_arguments(parser):
    parser.add_argument("--model", help="model directory (default: the shipped default model)")
    parser.add_argument("--families", default=",".join(DEFAULT_FAMILIES),
                        help="comma-separated families (scenario1..3, random_box, random_stack)")
    parser.add_argument("--launches", type=int, default=4, help="held-out launches per family (default 4)")
    parser.add_argument("--rollouts", type=int, default=2, help="of those, how many get free rollouts (default 2)")
    parser.add_argument("--steps", type=int, default=180, help="steps per launch (default 180)")
    parser.add_argument("--repeats", type=int, default=5, help="timing repeats (default 5)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--teacher-iterations", type=int,
                        help="judge §1-2 against this many passes (default: what the model was trained on)")
    parser.add_argument("--hops", type=int, default=None,
                        help="the hybrid's neighbour deferral in arbiters (default: as many as the passes left)")
    parser.add_argument("--out", help="also write the results here as JSON")


def run(args):
    from learner.defaults import default_model_dir

    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    path = Path(args.model) if args.model else default_model_dir()
    if path is None or not (path / "model.json").is_file():
        print(f"error: no model at {path}")
        return 2
    if args.launches < 1 or args.steps < 1 or args.repeats < 1 or args.rollouts < 0:
        print("error: --launches, --steps and --repeats must be >= 1, --rollouts >= 0")
        return 2
    model = load_model(path)
    families = [f.strip() for f in args.families.split(",") if f.strip()]
    teacher = args.teacher_iterations if args.teacher_iterations is not None else model_teacher_iterations(model)
    result = {"model": {"path": str(path), "version": model.version, "method": model.method,
                        "k_iterations": model.spec.k_iterations, "target_precision": model.target_precision},
              "teacher_iterations": teacher, "families": {}}
    for family in families:
        result["families"][family] = evaluate_family(model, family, args.launches, args.steps, args.rollouts,
                                                     args.seed, teacher_iterations=teacher,
                                                     hybrid={} if args.hops is None else {"hops": args.hops})
    scenes = {heldout_launches(f, 1, args.seed)[0].label: heldout_launches(f, 1, args.seed)[0].build()
              for f in families}
    scenes["pyramid_11"] = load_scene("pyramid_11")
    result["speed"] = speed(model, scenes, min(args.steps, 120), args.repeats)
    print_report(result)
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
        print(f"\nwrote {args.out}")
    return 0
