"""Engine speed: microseconds per step on big pyramids, beside pymunk (Chipmunk2D).

Both engines run the same scene (same boxes, masses, friction, gravity, time step and 10
iterations) side by side in one process, after a warm-up that excludes JIT compilation, their
timed repeats taking turns so that a machine's slow spell slows both; the figures are medians
over repeats, the ratio the median of each repeat's own (METRICS.md §4). Quote the ratios.
"""
import json
import math
import statistics
import time

from engine import World, load_scene
from engine.progress import progress
from engine.solvers.box2d_lite import Box2DLiteSolver
from bench.tracking import copy_state

SCENES = ("pyramid_20", "pyramid_40")


def time_block(step, steps):
    """Microseconds per step over `steps` calls of step()."""
    start = time.perf_counter()
    for _ in range(steps):
        step()
    return (time.perf_counter() - start) / steps * 1e6


def time_side_by_side(ours, theirs, steps, repeats):
    """(median us of ours, median us of theirs, median of the repeats' ratios), the two taking
    turns repeat by repeat."""
    pairs = [(time_block(ours, steps), time_block(theirs, steps)) for _ in range(repeats)]
    return (statistics.median(a for a, _ in pairs), statistics.median(b for _, b in pairs),
            statistics.median(a / b for a, b in pairs))


def pymunk_space(scene):
    """The scene as a pymunk space; Chipmunk multiplies frictions where Box2D-Lite takes the
    geometric mean, so each shape gets sqrt(mu) to make every pair's friction match."""
    import pymunk

    space = pymunk.Space()
    space.gravity = tuple(scene.gravity)
    space.iterations = scene.iterations
    # Box2D-Lite has no restitution and sleeps nothing; keep Chipmunk the same.
    for body_spec in scene.bodies:
        w, h = body_spec.size
        if body_spec.mass is None:
            body = pymunk.Body(body_type=pymunk.Body.STATIC)
        else:
            body = pymunk.Body(body_spec.mass, body_spec.mass * (w * w + h * h) / 12.0)
        body.position = tuple(body_spec.position)
        body.angle = body_spec.rotation
        if body_spec.mass is not None:
            body.velocity = tuple(body_spec.velocity)
            body.angular_velocity = body_spec.angular_velocity
        shape = pymunk.Poly.create_box(body, (w, h))
        shape.friction = math.sqrt(body_spec.friction)
        shape.elasticity = 0.0
        space.add(body, shape)
    return space


def zero_pass_steps(world, steps, repeats):
    """Median microseconds per step of the same step with zero contact passes (broad phase,
    collide, pre-step, integrate, the call), each taken from the state `world` is in, which
    then steps on: the part of the step that no contact solve can save."""
    probe = World(world.scene, solver=Box2DLiteSolver(0))
    samples = []
    for _ in range(repeats):
        seconds = 0.0
        for _ in range(steps):
            copy_state(probe, world)
            start = time.perf_counter()
            probe.step()
            seconds += time.perf_counter() - start
            world.step()
        samples.append(seconds / steps * 1e6)
    return statistics.median(samples)


def bench_scene(name, steps, repeats, warmup):
    scene = load_scene(name)
    world = World(scene)
    world.step(warmup)
    space = pymunk_space(scene)
    for _ in range(warmup):
        space.step(scene.dt)
    ours, theirs, ratio = time_side_by_side(world.step, lambda: space.step(scene.dt), steps, repeats)
    contacts = world.contact_count
    fixed = zero_pass_steps(world, steps, repeats)
    return {"scene": name, "bodies": len(scene.bodies), "contacts": contacts,
            "us_per_step": ours, "pymunk_us_per_step": theirs, "ratio_to_pymunk": ratio,
            "zero_pass_us_per_step": fixed}


def add_arguments(parser):
    parser.add_argument("--steps", type=int, default=60, help="steps per timed repeat (default 60)")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats; the median is reported (default 5)")
    parser.add_argument("--warmup", type=int, default=300,
                        help="untimed steps first, so both pyramids have settled (default 300)")
    parser.add_argument("--scenes", nargs="+", default=list(SCENES))
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    parser.add_argument("--no-work", action="store_true",
                        help="skip the adaptive-iteration and sleeping rows (bench/engine_work.py)")
    parser.add_argument("--adaptive-cost", action="store_true",
                        help="instead: adaptive iterations' step against the plain step on bomb_pyramid and "
                             "pyramid_20, with the passes each ran")


def run(args):
    if args.adaptive_cost:
        from bench import engine_work as bench_work

        bench_work.print_adaptive_cost(bench_work.adaptive_cost_rows(repeats=args.repeats))
        return 0
    rows = [bench_scene(name, args.steps, args.repeats, args.warmup)
            for name in progress(args.scenes, desc="bench engine")]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'scene':<14}{'bodies':>7}{'contacts':>9}{'ours us':>10}{'pymunk us':>11}{'ours/pymunk':>12}"
          f"{'0-pass us':>11}{'passes/pymunk':>15}")
    for r in rows:
        passes = max(r["us_per_step"] - r["zero_pass_us_per_step"], 0.0)
        print(f"{r['scene']:<14}{r['bodies']:>7}{r['contacts']:>9}{r['us_per_step']:>10.1f}"
              f"{r['pymunk_us_per_step']:>11.1f}{r['ratio_to_pymunk']:>12.2f}"
              f"{r['zero_pass_us_per_step']:>11.1f}{passes / r['pymunk_us_per_step']:>15.2f}")
    print("(0-pass: the same step with no contact passes, from the same states; passes/pymunk: the rest, the "
          "contact solve's passes and their schedule, in pymunk steps: no change outside the solve brings the "
          "step below it)")
    by_name = {r["scene"]: r for r in rows}
    if "pyramid_20" in by_name and "pyramid_40" in by_name:
        scale = by_name["pyramid_40"]["us_per_step"] / by_name["pyramid_20"]["us_per_step"]
        print(f"pyramid_40 / pyramid_20 (ours): {scale:.2f}x for "
              f"{by_name['pyramid_40']['bodies'] / by_name['pyramid_20']['bodies']:.2f}x the bodies")
    if not args.no_work:
        from bench import engine_work as bench_work

        bench_work.print_rows(bench_work.adaptive_rows(repeats=args.repeats),
                              bench_work.sleep_rows(repeats=args.repeats))
        bench_work.print_soft_rows(bench_work.soft_adaptive_rows(repeats=args.repeats))
    return 0
