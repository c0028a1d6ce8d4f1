"""`hybrid-impulse bench k-curve`: how many analytic passes is the network worth?

The seed paper's network predicts an arbiter's impulses with no solver pass first and scores
55-89 %. Ours takes the features after K cheap passes. For each K (default 0, 1, 2, 4, 8) and
each scenario, on held-out launches (teacher-forced, METRICS.md §1), side by side:

  passes alone  the rate of the K analytic passes with nothing after them;
  model         the rate of a model trained for that K (the shipped recipe, k_iterations = K);
  hybrid        the certified hybrid over that model: deferral, precision, rollouts tracking;
  cost          microseconds per step of analytic, learned and hybrid (one thread).

Beside the curve, the 10-pass answer's own sensitivity: the rate of one pass fewer (9), one
more (11) and of the converged answer (100 passes) against it. Where those are low, a model
must reproduce where this unconverged iteration stops more closely than the engine itself does.

The shipped model is K's model where its K is in the list; the others are trained once into
--models (datagen and training, a minute or two each) and reused when found there. With
--record, each model's point of the curve is written into its model.json ("curve"), where
`GET /v1/learner/models` shows it.

    hybrid-impulse bench k-curve --record --out docs/report  # k_curve.json, .md and .png
    hybrid-impulse bench k-curve --ks 0,2 --launches 2 --rollouts 1 --out /tmp/k
    hybrid-impulse bench k-curve --ks 2 --register ~/.local/share/hybrid-impulse   # serve's models
"""
import os

# METRICS.md §4: one thread for NumPy's BLAS (before NumPy loads).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import json  # noqa: E402
from pathlib import Path  # noqa: E402

from bench.evaluate import evaluate_family, time_steps  # noqa: E402
from bench.teacher_forcing import merge_teacher_forced, summarise_teacher_forced, teacher_forced  # noqa: E402
from engine.solvers.box2d_lite import Box2DLiteSolver  # noqa: E402
from learner.defaults import DEFAULT_CONFIG, DEFAULT_FEATURES, default_model_dir  # noqa: E402
from learner.factory import make_solver  # noqa: E402
from learner.atomic import write_text  # noqa: E402
from learner.model import load_model  # noqa: E402
from learner.sweeps import heldout_launches  # noqa: E402

FAMILIES = ("scenario1", "scenario2", "scenario3")
DEFAULT_KS = (0, 1, 2, 4, 8)
# The seed paper's prediction rates, lowest and highest scenario.
PAPER_RATES = (0.55, 0.89)
# Passes against the scene's 10 for the reference's own sensitivity: one fewer, one more, converged.
SENSITIVITY_PASSES = (9, 11, 100)


def record_curve(directory, point):
    """Write a model's point of `bench k-curve` into its model.json ("curve"), atomically; the
    weights are untouched."""
    path = Path(directory) / "model.json"
    info = json.loads(path.read_text())
    info["curve"] = point
    write_text(path, json.dumps(info, indent=1, sort_keys=True))

def model_for_k(k, models_dir, seed=0, show_progress=True):
    """(model, directory): the shipped model if its K is k, else models_dir/k{k}, trained there
    with the shipped recipe if it is not there yet."""
    from learner.datagen import PRESETS, generate
    from learner.features import FeatureSpec
    from learner.train import train_on_dataset

    shipped = default_model_dir()
    if shipped is not None and load_model(shipped).spec.k_iterations == k:
        return load_model(shipped), shipped
    path = Path(models_dir) / f"k{k}"
    if (path / "model.json").is_file():
        model = load_model(path)
        if model.spec.k_iterations == k:
            return model, path
        raise SystemExit(f"{path} holds a model for K = {model.spec.k_iterations}, not {k}")
    spec = FeatureSpec.from_dict({**DEFAULT_FEATURES, "k_iterations": k})
    data = generate(PRESETS["default"], spec, show_progress=show_progress)
    model = train_on_dataset(data, DEFAULT_CONFIG, seed=seed, show_progress=show_progress)
    model.info["version"] = f"box2d-lite-k{k}"
    path.parent.mkdir(parents=True, exist_ok=True)
    return load_model(model.save(path.parent, path.name)), path


def measure_family(model, family, launches, steps, rollouts, seed=0):
    """One K's point for one family, from evaluate's measures: the K passes' and the model's
    rates, the hybrid's deferral, precision and rollouts."""
    report = evaluate_family(model, family, launches, steps, rollouts, seed, show_progress=False)
    measures = report["teacher_forced"]
    hybrid = measures["hybrid"].get("hybrid", {})  # absent while nothing touched anything
    return {"passes_rate": measures[f"analytic_{model.spec.k_iterations}_iterations"]["prediction_rate"],
            "model_rate": measures["learned"]["prediction_rate"], "hybrid_rate": measures["hybrid"]["prediction_rate"],
            "deferral": hybrid.get("deferral_rate"), "precision": hybrid.get("acceptance_precision"),
            "rollouts": rollouts, "rollouts_tracking": sum(r["hybrid"]["tracks"] for r in report["rollouts"])}


def measure_cost(model, family, steps, repeats, seed=0):
    """Microseconds per step of analytic, learned and hybrid on one held-out launch, side by side."""
    scene = heldout_launches(family, 1, seed)[0].build()
    row = {kind: time_steps(scene, make_solver(kind, scene, model), steps, repeats)
           for kind in ("analytic", "learned", "hybrid")}
    row["learned_ratio"] = row["learned"] / row["analytic"]
    row["hybrid_ratio"] = row["hybrid"] / row["analytic"]
    return row


def sensitivity(family, launches, steps, seed=0):
    """{str(passes): rate} of SENSITIVITY_PASSES analytic passes against the scene's own (METRICS.md
    §1, teacher-forced on the held-out launches the curve uses); string keys, as JSON keeps them."""
    totals = {}
    for launch in heldout_launches(family, launches, seed):
        solvers = {str(n): Box2DLiteSolver(iterations=n) for n in SENSITIVITY_PASSES}
        merge_teacher_forced(totals, teacher_forced(launch.build(), solvers, steps))
    return {n: m["prediction_rate"] for n, m in summarise_teacher_forced(totals).items()}


def k_curve(ks, models_dir, launches, steps, rollouts, repeats, seed=0, show_progress=True):
    points = []
    for k in ks:
        model, path = model_for_k(k, models_dir, seed, show_progress)
        point = {"k": k, "model": str(path), "version": model.version, "families": {}}
        for family in FAMILIES:
            point["families"][family] = measure_family(model, family, launches, steps, rollouts, seed)
            point["families"][family]["cost"] = measure_cost(model, family, min(steps, 120), repeats, seed)
            if show_progress:
                f = point["families"][family]
                print(f"K = {k}  {family}: passes {_pct(f['passes_rate'])}  model {_pct(f['model_rate'])}  "
                      f"hybrid deferral {_pct(f['deferral'])} precision {_pct(f['precision'])}  "
                      f"rollouts {f['rollouts_tracking']}/{f['rollouts']}  learned {f['cost']['learned_ratio']:.2f}x  "
                      f"hybrid {f['cost']['hybrid_ratio']:.2f}x", flush=True)
        points.append(point)
    reference = {family: sensitivity(family, launches, steps, seed) for family in FAMILIES}
    if show_progress:
        for family, rates in reference.items():
            print(f"the 10 passes' sensitivity, {family}: " + "  ".join(
                f"{n} passes {_pct(rate)}" for n, rate in rates.items()), flush=True)
    return {"launches": launches, "steps": steps, "rollouts": rollouts, "repeats": repeats, "seed": seed,
            "paper_rates": PAPER_RATES, "points": points, "sensitivity": reference}


def register_models(result, registry_root):
    """Register every model of the curve whose K the registry has no model of yet."""
    from learner.registry import ModelRegistry

    registry = ModelRegistry(registry_root)
    registry.ensure_default()
    for point in result["points"]:
        model = load_model(point["model"])
        if registry.version_for_k(model.method, point["k"]) is None:
            print(f"registered K = {point['k']} as {registry.register(model)} in {registry.root}")


def _percent(x):
    return float("nan") if x is None else 100 * x


def _pct(x):
    return "-" if x is None else f"{100 * x:.1f} %"


def markdown(result, command):
    lines = ["# How many passes is the network worth?", "",
             f"`{command}`: for each K, the rate of the K analytic passes alone and of a model trained for",
             "that K (METRICS.md §1, teacher-forced on held-out launches: "
             f"{result['launches']} per scenario x {result['steps']} steps), the certified hybrid's rate (its",
             "kept answers and the analytic answers of what it defers), deferral, precision and rollouts, and",
             "the cost of a step against the analytic one (same process, one",
             f"thread). The seed paper scores {PAPER_RATES[0]:.0%}-{PAPER_RATES[1]:.0%} with no pass at all (K = 0).", "",
             "| K | scenario | passes alone | model | hybrid rate | hybrid deferral | hybrid precision "
             "| hybrid rollouts tracking "
             "| learned cost | hybrid cost |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for point in result["points"]:
        for family, f in point["families"].items():
            lines.append(f"| {point['k']} | {family} | {_pct(f['passes_rate'])} | {_pct(f['model_rate'])} | "
                         f"{_pct(f['hybrid_rate'])} | {_pct(f['deferral'])} | {_pct(f['precision'])} | "
                         f"{f['rollouts_tracking']} / {f['rollouts']} | "
                         f"{f['cost']['learned_ratio']:.2f}x | {f['cost']['hybrid_ratio']:.2f}x |")
    lines += ["", "The reference's own sensitivity: the rate, by the same rule, of other pass counts against",
              "the 10 passes. A model at any K is judged against an answer that one pass more or fewer moves",
              "this far.", "",
              "| scenario | " + " | ".join(f"{n} passes" for n in SENSITIVITY_PASSES) + " |",
              "|---|" + "---|" * len(SENSITIVITY_PASSES)]
    for family, rates in result.get("sensitivity", {}).items():
        lines.append(f"| {family} | " + " | ".join(_pct(rates.get(str(n)))
                                                  for n in SENSITIVITY_PASSES) + " |")
    lines += ["", "![rate against K](k_curve.png)", ""]
    return "\n".join(lines)


def plot(result, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.axhspan(100 * PAPER_RATES[0], 100 * PAPER_RATES[1], color="0.9", label="the seed paper (K = 0)")
    ks = [p["k"] for p in result["points"]]
    for family, colour in zip(FAMILIES, ("tab:blue", "tab:orange", "tab:green")):
        passes = [_percent(p["families"][family]["passes_rate"]) for p in result["points"]]
        model = [_percent(p["families"][family]["model_rate"]) for p in result["points"]]
        ax.plot(ks, passes, "--o", color=colour, label=f"{family}: K passes alone")
        ax.plot(ks, model, "-s", color=colour, label=f"{family}: model for K")
        rates = result.get("sensitivity", {}).get(family, {})
        nine = rates.get("9")
        if nine is not None:
            ax.plot([9], [_percent(nine)], "x", color=colour, markersize=9)
    ax.plot([], [], "xk", label="9 passes alone (one fewer than the reference)")
    ax.set_xlabel("K (analytic passes before the network)")
    ax.set_ylabel("prediction rate against the 10 passes (%)")
    ax.set_xticks(sorted(set(ks) | {9}))
    ax.set_ylim(0, 101)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def add_arguments(parser):
    parser.add_argument("--ks", default=",".join(str(k) for k in DEFAULT_KS), help="comma-separated K values")
    parser.add_argument("--models", default="data/k-curve", help="where models for other K are trained and kept")
    parser.add_argument("--launches", type=int, default=4, help="held-out launches per scenario (default 4)")
    parser.add_argument("--steps", type=int, default=180)
    parser.add_argument("--rollouts", type=int, default=2, help="of those, how many get hybrid rollouts (default 2)")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats (default 3)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="write k_curve.json, k_curve.md and k_curve.png here")
    parser.add_argument("--register", metavar="DATA_DIR", default=None,
                        help="register each trained model of a K that the service's registry under DATA_DIR "
                             "lacks (not activated; worlds pick it with model_k)")
    parser.add_argument("--record", action="store_true",
                        help="write each model's point into its model.json (the shipped one's too)")


def run(args):
    try:
        ks = [int(k) for k in args.ks.split(",") if k.strip()]
    except ValueError:
        print("error: --ks: comma-separated whole numbers, e.g. 0,1,2,4,8")
        return 2
    if not ks or min(ks) < 0 or max(ks) > 10:
        print("error: --ks: each K from 0 to 10 (the scene's passes)")
        return 2
    if args.launches < 1 or args.steps < 1 or args.repeats < 1 or not 0 <= args.rollouts <= args.launches:
        print("error: --launches, --steps and --repeats must be >= 1, --rollouts from 0 to --launches")
        return 2
    import torch

    torch.set_num_threads(1)
    result = k_curve(ks, args.models, args.launches, args.steps, args.rollouts, args.repeats, args.seed)
    for point in result["points"] if args.record else ():
        record_curve(point["model"], {"k": point["k"], "launches": result["launches"], "steps": result["steps"],
                                      "families": point["families"]})
    if args.register:
        from service.settings import models_dir

        register_models(result, models_dir(args.register))
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        command = "hybrid-impulse bench k-curve " + " ".join(
            f"--{name} {value}" for name, value in (("ks", args.ks), ("launches", args.launches),
                                                    ("rollouts", args.rollouts)))
        (out / "k_curve.json").write_text(json.dumps(result, indent=1))
        (out / "k_curve.md").write_text(markdown(result, command))
        plot(result, out / "k_curve.png")
        print(f"wrote {out}/k_curve.json, k_curve.md and k_curve.png")
    return 0
