"""`hybrid-impulse bench stability`: the hard-case suite with every method, as a table.

Each case of bench.hard_cases.SUITE runs for 20 s of simulated time (METRICS.md section 5)
with each method in METHODS, by its own analytic solve (the soft-step learner, whose hybrid row
this table had, is retired).
"""
import sys
import time

from bench.hard_cases import CRITERIA, SECONDS, SUITE, case_scene, measure, run_case

METHODS = ("box2d-lite", "soft-step")


def add_arguments(parser):
    parser.add_argument("--cases", nargs="*", default=None, help="case names (default: the whole suite)")
    parser.add_argument("--seconds", type=float, default=SECONDS, help="simulated time per case (default 20)")
    parser.add_argument("--substeps", type=int, default=None,
                        help="soft-step substeps (default: the method's, 4); its springs stiffen with them")
    parser.add_argument("--soft", action="append", default=[], metavar="KEY=VALUE",
                        help="a soft-step option for every soft-step row (a key of its solver block, a JSON "
                             "value, e.g. linear_slop=0.003); repeatable")
    parser.add_argument("--random", type=int, default=None, metavar="N",
                        help="instead: N seeded random variants of every category (bench/hard_case_variants.py), "
                             "the pass rate per category and the failing seeds")
    parser.add_argument("--seed", type=int, default=0, help="with --random: the first seed (default 0)")
    parser.add_argument("--categories", nargs="*", default=None,
                        help="with --random: only these categories (e.g. 'tall stack' overlap)")
    parser.add_argument("--verbose", action="store_true", help="with --random: a row per variant")
    parser.add_argument("--cost", action="store_true",
                        help="instead: microseconds per step of soft-step vs box2d-lite, side by side, on "
                             "pyramid_20 and tall_stack_40 (--cases picks scenes)")
    parser.add_argument("--compare", action="store_true",
                        help="instead: soft-step against box2d-lite on pyramid_11 and the bomb scenes, per "
                             "checkpoint beside box2d-lite's envelope (--cases picks scenes)")


def _cell(value):
    return "-" if value is None else ("pass" if value else "FAIL")


def compare(scenes=None, soft_options=None):
    """soft-step vs box2d-lite per scene and checkpoint beside box2d-lite's own envelope
    (bench/method_compare.py says what is run and what 'stable' means)."""
    from bench.method_compare import SCENES, compare_scene  # noqa: PLC0415 (only this command)

    print("max body distance (m) of soft-step from box2d-lite, beside box2d-lite's envelope "
          "(METRICS.md 3: the larger of 9 iterations and 1e-7 m moves); 20 s each")
    print(f"{'scene':<18}{'step':>5}{'diff':>9}{'dy':>8}{'lite9':>9}{'1e-7 m':>9}{'envelope':>10}"
          f"{'lite11':>9}{'soft-1':>9}{'nearest':>9}  within max(0.05, envelope)")
    summary = []
    for name in scenes or SCENES:
        result = compare_scene(name, soft_options=soft_options)
        for row in result["rows"]:
            print(f"{name:<18}{row['step']:>5}{row['diff']:>9.4f}{row['dy']:>8.4f}{row['iterations']:>9.4f}"
                  f"{row['rounding']:>9.4f}{row['envelope']:>10.4f}{row['lite11']:>9.4f}"
                  f"{row['soft_envelope']:>9.4f}{row['nearest']:>9.4f}  {'yes' if row['within'] else 'no'}")
        verdicts = []
        for label, checks in result["checks"].items():
            failed = [c for c, ok in checks.items() if not ok]
            verdicts.append(f"{label} {'stable' if not failed else 'NOT stable (' + ', '.join(failed) + ')'}")
        shaky = [label for label, ok in result["variants_stable"].items() if not ok and label not in ("lite", "soft")]
        if shaky:
            verdicts.append(f"not stable either: {', '.join(shaky)}")
        print(f"{'':<18}{'; '.join(verdicts)}", flush=True)
        summary.append(result)
    print()
    print("where both are stable (finite, no body faster than the scene's fall allows, every body on "
          "the ground and at rest after 20 s; pyramid_11 also keeps METRICS.md 5's pyramid criterion):")
    for result in summary:
        if not result["both_stable"]:
            print(f"  {result['scene']:<18}not compared: not both stable")
            continue
        last = result["rows"][-1]
        # The two-sided envelope counts 11 iterations only where that rollout is stable too.
        two_sided = max(last["envelope"], last["lite11"] if result["variants_stable"]["lite11"] else 0.0)
        print(f"  {result['scene']:<18}difference {last['diff']:.3f} m at step {last['step']} "
              f"(box2d-lite's envelope {last['envelope']:.3f} m, two-sided {two_sided:.3f} m): "
              f"{_verdict(last['diff'], last['envelope'], two_sided)}")
    print("diff: soft-step vs box2d-lite; dy: the largest height difference of a body (settling); "
          "lite9 / 1e-7 m / lite11: box2d-lite vs itself with 9 iterations / moved start positions / "
          "11 iterations; soft-1: soft-step vs itself with one substep fewer; nearest: soft-step vs the "
          "closest of box2d-lite with 10, 9 and 11 iterations")
    return 0


def _soft_options(pairs):
    """{key: value} from KEY=VALUE strings, checked as a soft-step solver block is."""
    import json  # noqa: PLC0415

    from engine.catalog import scene_dict  # noqa: PLC0415
    from engine.scene import SceneError, scene_from_dict  # noqa: PLC0415

    options = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise ValueError(f"{pair!r} is not KEY=VALUE")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            raise ValueError(f"{pair!r}: the value is not JSON") from None
    if options:
        data = scene_dict("single_box")
        data["solver"] = {"method": "soft-step", **options}
        try:
            scene_from_dict(data)
        except SceneError as err:
            raise ValueError(str(err)) from None
    return options


def _verdict(diff, envelope, two_sided):
    """Where a difference stands: a few centimetres, inside box2d-lite's own envelope, or out."""
    if diff <= 0.05:
        return "within 0.05 m"
    if diff <= envelope:
        return "within box2d-lite's envelope"
    if diff <= two_sided:
        return "within box2d-lite's two-sided envelope (9 and 11 iterations)"
    return f"outside: {diff / max(0.05, envelope):.1f}x max(0.05 m, envelope)"


COST_SCENES = ("pyramid_20", "tall_stack_40")


def cost(scene_names=COST_SCENES, warmup=120, repeats=31, steps=10, soft_options=None):
    """us/step of each method per scene (METRICS.md section 4): the two worlds step in turns,
    `steps` steps each, `repeats` times, timed by the thread's CPU time (a shared machine's other
    processes stay out); prints the medians and the median of the per-turn ratios (a slow spell
    slows both sides of one turn alike, so the ratio is the steadier number)."""
    import numpy as np

    from engine import World
    from engine.catalog import scene_dict
    from engine.scene import scene_from_dict

    for scene_name in scene_names:
        worlds = {}
        for method in ("box2d-lite", "soft-step"):
            data = scene_dict(scene_name)
            options = (soft_options or {}) if method == "soft-step" else {}
            data["solver"] = {"method": method, **options}
            worlds[method] = World(scene_from_dict(data))
            worlds[method].step(warmup)  # JIT compilation and the first impacts stay out
        times = {m: [] for m in worlds}
        for _ in range(repeats):
            for method, world in worlds.items():
                start = time.thread_time()
                world.step(steps)
                times[method].append((time.thread_time() - start) / steps * 1e6)
        for method, us in times.items():
            print(f"{scene_name} {method:<11} {float(np.median(us)):9.1f} us/step (median of {repeats} x {steps} "
                  "steps)")
        ratios = np.array(times["soft-step"]) / np.array(times["box2d-lite"])
        print(f"{scene_name} soft-step{' ' + str(soft_options) if soft_options else ''} / box2d-lite: "
              f"{float(np.median(ratios)):.2f}x (median per-turn ratio; quartiles "
              f"{float(np.percentile(ratios, 25)):.2f}-{float(np.percentile(ratios, 75)):.2f}; soft-step at "
              f"{worlds['soft-step'].method.substeps} substeps)", flush=True)
    return 0


def run(args):
    if args.substeps is not None and not 1 <= args.substeps <= 64:
        print("--substeps: must be from 1 to 64", file=sys.stderr)
        return 2
    soft_options = {} if args.substeps is None else {"substeps": args.substeps}
    try:
        soft_options.update(_soft_options(args.soft))
    except ValueError as err:
        print(f"--soft: {err}", file=sys.stderr)
        return 2
    if args.cost:
        return cost(args.cases or COST_SCENES, soft_options=soft_options)
    if args.random is not None:
        from bench.hard_cases import CATEGORIES  # noqa: PLC0415

        unknown = set(args.categories or ()) - set(CATEGORIES)
        if args.random < 1 or unknown or args.seconds <= 0:
            print("--random: N must be at least 1, --seconds positive, --categories among "
                  f"{', '.join(CATEGORIES)}", file=sys.stderr)
            return 2
        return random_table(args.random, args.seed, args.categories or CATEGORIES, args.seconds, soft_options,
                            args.verbose)
    if args.compare:
        from engine.catalog import scene_dict  # noqa: PLC0415
        from engine.scene import SceneError  # noqa: PLC0415

        for name in args.cases or ():
            try:
                scene_dict(name)
            except SceneError as err:
                print(f"--cases: {err}", file=sys.stderr)
                return 2
        return compare(args.cases, soft_options)
    cases = SUITE if not args.cases else [c for c in SUITE if c.label in args.cases]
    unknown = set(args.cases or ()) - {c.label for c in SUITE}
    if unknown:
        print(f"--cases: unknown case(s) {', '.join(sorted(unknown))} (known: {', '.join(c.label for c in SUITE)})",
              file=sys.stderr)
        return 2
    if args.seconds <= 0:
        print("--seconds: must be positive", file=sys.stderr)
        return 2
    header = (f"{'case':<22}{'method':<18}" + "".join(f"{c:<10}" for c in CRITERIA)
              + f"{'max pen m':>10}{'E drift m':>10}{'h lost m':>10}{'peak m/s':>10}{'final m/s':>10}{'wall s':>8}")
    print(header)
    passed = {}
    for row in table_rows(cases, args.seconds, soft_options):
        checks, out = row["checks"], row["measures"]
        passed.setdefault(row["method"], []).append(row["passed"])
        print(f"{row['case']:<22}{row['method']:<18}" + "".join(f"{_cell(checks.get(c)):<10}" for c in CRITERIA)
              + f"{out['max_penetration']:>10.4f}{out['energy_drift']:>10.3f}{out['height_lost']:>10.3f}"
              + f"{out['peak_speed']:>10.2f}{out['final_speed']:>10.3f}{row['wall_s']:>8.1f}", flush=True)
    print()
    for label, results in passed.items():
        print(f"{label}: {sum(results)} of {len(results)} hard cases pass")
    return 0


def random_rows(count, seed=0, categories=None, seconds=SECONDS, soft_options=None):
    """One row per variant (seeds seed .. seed + count - 1 of each category) and method,
    as measured (a generator): {"category", "seed", "kind", "method", "checks", "passed",
    "measures", "wall_s"}."""
    from bench.hard_case_variants import variant, variant_scene  # noqa: PLC0415
    from bench.hard_cases import CATEGORIES  # noqa: PLC0415

    for category in categories or CATEGORIES:
        for s in range(seed, seed + count):
            v = variant(category, s)
            for method in METHODS:
                scene = variant_scene(v, method, soft_options if method == "soft-step" else None)
                start = time.perf_counter()
                checks, out = measure(run_case(scene, seconds), category)
                yield {"category": category, "seed": s, "kind": v.kind, "method": method, "checks": checks,
                       "passed": all(checks.values()), "measures": out, "wall_s": time.perf_counter() - start}


def random_table(count, seed, categories, seconds=SECONDS, soft_options=None, verbose=False):
    """Pass rates per category and method over seeded variants, with the failing seeds
    (replay one: --random 1 --seed S --categories CATEGORY --verbose)."""
    results = {}  # (method, category) -> [(seed, passed, failed criteria)]
    print(f"{count} seeded variants per category (seeds {seed}..{seed + count - 1}), {seconds:g} s each"
          + (f", soft-step options {soft_options}" if soft_options else ""), flush=True)
    for row in random_rows(count, seed, categories, seconds, soft_options):
        failed = [c for c, ok in row["checks"].items() if not ok]
        results.setdefault((row["method"], row["category"]), []).append((row["seed"], row["passed"], failed))
        if verbose or not row["passed"]:
            out = row["measures"]
            print(f"  {row['category']:<12} seed {row['seed']:<5} {row['method']:<17} "
                  f"{'pass' if row['passed'] else 'FAIL ' + ','.join(failed):<22} {row['kind']:<40} "
                  f"h lost {out['height_lost']:7.3f}  sideways {out.get('sideways', 0.0):6.3f}  "
                  f"peak {out['peak_speed']:7.2f}  final {out['final_speed']:6.3f}  "
                  f"pen {out['max_penetration']:.4f}  {row['wall_s']:5.1f} s", flush=True)
    print()
    print(f"{'method':<18}{'category':<13}{'passed':>8}{'rate':>8}  failing seeds")
    for method in dict.fromkeys(m for m, _ in results):
        total = passed = 0
        for category in categories:
            rows = results.get((method, category), [])
            ok = sum(p for _, p, _ in rows)
            total, passed = total + len(rows), passed + ok
            failing = " ".join(f"{s}({','.join(f)})" for s, p, f in rows if not p)
            print(f"{method:<18}{category:<13}{ok:>4}/{len(rows):<3}{ok / max(1, len(rows)):>8.0%}  {failing or '-'}")
        print(f"{method:<18}{'overall':<13}{passed:>4}/{total:<3}{passed / max(1, total):>8.1%}")
    return 0


def table_rows(cases=SUITE, seconds=SECONDS, soft_options=None):
    """The table's rows, one per case and method, as they are measured (a generator):
    {"case", "category", "method", "checks": {criterion: bool or None}, "passed",
    "measures": bench.hard_cases.measure's numbers, "wall_s"}."""
    for case in cases:
        for method in METHODS:
            scene = case_scene(case, method, soft_options if method == "soft-step" else None)
            start = time.perf_counter()
            checks, out = measure(run_case(scene, seconds), case.category)
            yield {"case": case.label, "category": case.category, "method": method, "checks": checks,
                   "passed": all(checks.values()), "measures": out, "wall_s": time.perf_counter() - start}
