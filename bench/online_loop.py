"""`hybrid-impulse bench online`: the hybrid as a new user meets it, each figure beside its baseline.

    hybrid-impulse bench online                    # every part
    hybrid-impulse bench online --parts pyramid,cost

Parts:
  pyramid  pyramid_11 settling (steps 30-300) and at rest (300-600): the hybrid's learned,
           converged and deferred arbiters, and its largest body speed beside the analytic world's.
  cost     300 steps after 30, in this process: the analytic step, the hybrid without a buffer
           and the hybrid writing to a buffer (flushed at the end, as the service does before it
           answers), interleaved, median over --repeats, on pyramid_11, bomb_pyramid, bomb_stack
           and bomb_box; with each hybrid's deferral beside its time.
  http     the same 300 steps over HTTP on a fresh server: the analytic world, the hybrid with the
           buffer's default budget and with a budget of zero (no buffer writes).
  loop     families the shipped model has not seen: the hybrid's deferral on held-out launches,
           a buffer filled by a few training launches, one retraining, the deferral again.
  network  where the hybrid asks the network: 300 steps after 30 on pyramid_11, pyramid_20 and
           bomb_pyramid, the share of arbiters asked, skipped (the island skip) and deferred, and
           how many answers the network gave that were kept.
  certificate
           the certificate's tolerance against deferral and precision (teacher-forced, held-out
           launches of scenarios 2 and 3), and the floor: the share of arbiters whose residual
           is under the tolerance after the 8 cheap passes, after the network, after 10 passes.
"""
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.teacher_forcing import merge_teacher_forced, summarise_teacher_forced, teacher_forced
from engine import World, load_scene
from engine.catalog import scene_dict
from engine.integrate import integrate_velocities
from engine.scene import scene_from_dict
from engine.solvers.box2d_lite import iterate
from learner.buffer import DeferralBuffer
from learner.defaults import default_model_dir
from learner.factory import make_solver
from learner.features import feature_args, impulses
from learner.forward import forward, mean_prediction
from learner.impulses import apply_impulses
from engine.solvers.certified import residuals
from learner.learned_step import cheap_passes, featurise
from learner.model import load_model
from learner.registry import ModelRegistry
from learner.retrain import retrain
from learner.sweeps import heldout_launches

COST_SCENES = ("pyramid_11", "bomb_pyramid", "bomb_stack", "bomb_box")
PARTS = ("pyramid", "cost", "http", "loop", "network", "certificate")
NETWORK_SCENES = ("pyramid_11", "pyramid_20", "bomb_pyramid")
# The reasons of arbiters the network answered (a skipped or out-of-domain one was not asked).
ASKED = ("uncertain", "inadmissible", "uncertified")
CERTIFICATES = (1.0, 2.0, 3.0, 5.0)


def add_arguments(parser):
    parser.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated parts ({', '.join(PARTS)})")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats (default 3)")
    parser.add_argument("--families", default=",".join(FAMILIES), help="families of the loop part")
    parser.add_argument("--launches", type=int, default=4, help="held-out launches of the certificate part")


# ------------------------------------------------------------------ counting


def _count(world, steps):
    """Step `world`; returns (learned, converged, deferred) summed over the steps."""
    totals = np.zeros(3, dtype=np.int64)
    for _ in range(steps):
        stats = world.step()
        totals += (stats.get("learned", 0), stats.get("converged", 0), stats.get("deferred", 0))
    return totals


def _share(totals):
    n = totals.sum()
    return totals / n if n else totals.astype(float)


def pyramid(model):
    scene = load_scene("pyramid_11")
    analytic, hybrid = World(scene), World(scene, solver=make_solver("hybrid", scene, model))
    analytic.step(30)
    hybrid.step(30)
    print("pyramid_11: the hybrid's arbiters (learned / converged / deferred) and the largest body speed")
    for start, end in ((30, 300), (300, 600)):
        totals = _count(hybrid, end - start)
        analytic.step(end - start)
        learned, converged, deferred = _share(totals)
        speed = float(np.hypot(*hybrid.vel.T).max())
        reference = float(np.hypot(*analytic.vel.T).max())
        print(f"  steps {start:>3}-{end:<3}  learned {100 * learned:5.1f} %  converged {100 * converged:5.1f} %  "
              f"deferred {100 * deferred:5.1f} %   largest speed at step {end}: hybrid {speed:.4f} m/s, "
              f"analytic {reference:.4f} m/s")


def network_use(model):
    print("where the hybrid asks the network, 300 steps after 30 (shares of all arbiter solves):")
    for name in NETWORK_SCENES:
        scene = load_scene(name)
        world = World(scene, solver=make_solver("hybrid", scene, model))
        world.step(30)
        totals = dict.fromkeys(("arbiters", "learned", "deferred", "skipped", "asked"), 0)
        for _ in range(300):
            stats = world.step()
            reasons = stats["deferral_reasons"]
            totals["arbiters"] += stats["learned"] + stats["converged"] + stats["deferred"]
            totals["learned"] += stats["learned"]
            totals["deferred"] += stats["deferred"]
            totals["skipped"] += reasons["skipped"]
            totals["asked"] += stats["learned"] + sum(reasons[r] for r in ASKED)
        n = max(totals["arbiters"], 1)
        print(f"  {name:<13} asked {100 * totals['asked'] / n:5.1f} %  skipped {100 * totals['skipped'] / n:5.1f} %  "
              f"deferred {100 * totals['deferred'] / n:5.1f} %  learned answers kept {totals['learned']}")


# ------------------------------------------------------------------ cost in process


def _timed(scene, solver, buffer_solver=None):
    """Seconds for 300 steps after 30 (a hybrid with a buffer flushes at the end), and the deferral."""
    world = World(scene, solver=solver)
    world.step(30)
    if solver is not None and hasattr(solver, "flush"):
        solver.flush()
    started = time.perf_counter()
    totals = _count(world, 300)
    if solver is not None and hasattr(solver, "flush"):
        solver.flush()
    return time.perf_counter() - started, _share(totals)[2]


def cost(model, repeats):
    print(f"in process, 300 steps after 30, median of {repeats} (ms; ratio against the line before it):")
    root = Path(tempfile.mkdtemp(prefix="bench-online-"))
    for name in COST_SCENES:
        scene = load_scene(name)
        samples = {"analytic": [], "hybrid": [], "hybrid + buffer": []}
        deferral = {}
        for repeat in range(repeats):
            buffer = DeferralBuffer(root / f"{name}-{repeat}.sqlite3")
            makers = {"analytic": lambda: None,
                      "hybrid": lambda: make_solver("hybrid", scene, model),
                      "hybrid + buffer": lambda: make_solver("hybrid", scene, model, buffer, name)}
            order = list(makers) if repeat % 2 == 0 else list(reversed(makers))
            for kind in order:
                seconds, deferred = _timed(scene, makers[kind]())
                samples[kind].append(seconds)
                deferral[kind] = deferred
            buffer.close()
        ms = {kind: 1e3 * statistics.median(v) for kind, v in samples.items()}
        print(f"  {name:<13} analytic {ms['analytic']:7.1f}   hybrid {ms['hybrid']:7.1f} "
              f"({ms['hybrid'] / ms['analytic']:.2f}x, deferred {100 * deferral['hybrid']:.1f} %)   "
              f"hybrid + buffer {ms['hybrid + buffer']:7.1f} ({ms['hybrid + buffer'] / ms['hybrid']:.2f}x the hybrid)")


# ------------------------------------------------------------------ cost over HTTP


def _http_run(url, scene, solver, repeats):
    import httpx

    samples, stats = [], None
    with httpx.Client(base_url=url, timeout=600) as client:
        for _ in range(repeats):
            world = client.post("/v1/worlds", json={"scene": scene, "solver": solver}).json()["world_id"]
            client.post(f"/v1/worlds/{world}/step", json={"steps": 30})
            started = time.perf_counter()
            body = client.post(f"/v1/worlds/{world}/step", json={"steps": 300}).json()
            samples.append(time.perf_counter() - started)
            stats = body["stats"]
            client.delete(f"/v1/worlds/{world}")
    return 1e3 * statistics.median(samples), stats


def http(repeats):
    from bench.launcher import start_server

    print(f"over HTTP, 300 steps after 30 in one request, median of {repeats} (ms):")
    root = Path(tempfile.mkdtemp(prefix="bench-online-http-"))
    servers = {}
    for label, env in (("buffer", {}), ("no buffer", {"HYBRID_IMPULSE_BUFFER_CASES_PER_SECOND": "0"})):
        servers[label] = start_server(root / label.replace(" ", "-"), root / f"{label}.log", env=env)
    try:
        for name in COST_SCENES:
            analytic, _ = _http_run(servers["buffer"][1], name, "analytic", repeats)
            with_buffer, stats = _http_run(servers["buffer"][1], name, "hybrid", repeats)
            without, _ = _http_run(servers["no buffer"][1], name, "hybrid", repeats)
            deferred = stats["deferred"] / max(stats["arbiters"], 1)
            print(f"  {name:<13} analytic {analytic:7.1f}   hybrid {without:7.1f} ({without / analytic:.2f}x)   "
                  f"hybrid + buffer {with_buffer:7.1f} ({with_buffer / without:.2f}x the hybrid; "
                  f"{with_buffer / analytic:.2f}x analytic; deferred {100 * deferred:.1f} %)")
    finally:
        for proc, _ in servers.values():
            proc.terminate()
            proc.wait(timeout=30)


# ------------------------------------------------------------------ the loop


def _family(name, x):
    """A launch of a family the shipped model was not trained on."""
    if name == "grippy_stack":  # scenario 2 with friction 0.8 everywhere (trained: 0.2)
        data = scene_dict("bomb_stack", {"x": x})
        for body in data["bodies"]:
            body["friction"] = 0.8
    elif name == "heavy_stack":  # scenario 2 with 8 kg boxes (trained: 1 kg)
        data = scene_dict("bomb_stack", {"x": x})
        for body in data["bodies"][1:-1]:
            body["mass"] = 8.0
    elif name == "tall_stack":  # scenario 2 with 16 boxes (trained: 10)
        data = scene_dict("bomb_stack", {"x": x, "boxes": 16})
    elif name == "small_pyramid":  # scenario 3 with 7 rows (trained: 11)
        data = scene_dict("bomb_pyramid", {"x": x, "rows": 7})
    else:
        raise ValueError(f"unknown family {name!r}")
    data["name"] = f"{name}({x})"
    return scene_from_dict(data)


FAMILIES = ("grippy_stack", "heavy_stack", "tall_stack", "small_pyramid")
TRAIN_X = (-4.0, -2.5, -1.0, 0.5, 2.0, 3.5)
HELDOUT_X = (-3.25, -0.25, 1.25, 2.75)
STEPS = 180


def family_deferral(model, family):
    """(learned, converged, deferred) shares and the reasons over held-out launches of a family."""
    totals = np.zeros(3, dtype=np.int64)
    reasons = {}
    for x in HELDOUT_X:
        scene = _family(family, x)
        world = World(scene, solver=make_solver("hybrid", scene, model))
        for _ in range(STEPS):
            stats = world.step()
            totals += (stats["learned"], stats["converged"], stats["deferred"])
            for reason, count in stats["deferral_reasons"].items():
                reasons[reason] = reasons.get(reason, 0) + count
    return _share(totals), {k: v for k, v in reasons.items() if v}


def loop(families):
    print(f"the loop: held-out deferral before and after one retraining on a buffer of {len(TRAIN_X)} launches")
    root = Path(tempfile.mkdtemp(prefix="bench-loop-"))
    registry = ModelRegistry(root / "registry")  # one registry: its base data is generated once
    default = registry.ensure_default()
    for family in families:
        registry.activate(default)
        buffer = DeferralBuffer(root / f"{family}.sqlite3")
        before, reasons = family_deferral(registry.load(), family)
        model = registry.load()
        for x in TRAIN_X:
            scene = _family(family, x)
            solver = make_solver("hybrid", scene, model, buffer, family)
            World(scene, solver=solver).step(STEPS)
            solver.flush()
        result = retrain(registry, buffer, seed=0)
        after, reasons_after = family_deferral(registry.load(), family)
        print(f"  {family:<14} before: deferred {100 * before[2]:5.1f} % (learned {100 * before[0]:.1f} %) {reasons}")
        print(f"  {'':<14} buffer {buffer.size()} cases; retraining {result['state']} ({result['model_version']})")
        print(f"  {'':<14} after:  deferred {100 * after[2]:5.1f} % (learned {100 * after[0]:.1f} %) {reasons_after}")
        buffer.close()


def certificate_curve(model, launches):
    print(f"the certificate's tolerance (x 0.01 m_eff |g| dt), teacher-forced, {launches} held-out launches x 180 steps")
    for family in ("scenario2", "scenario3"):
        totals = {}
        for launch in heldout_launches(family, launches, 0):
            scene = launch.build()
            solvers = {c: make_solver("hybrid", scene, model, certificate=c) for c in CERTIFICATES}
            merge_teacher_forced(totals, teacher_forced(scene, solvers, 180))
        for c, measures in summarise_teacher_forced(totals).items():
            h = measures["hybrid"]
            print(f"  {family}  certificate {c:g}: deferral {100 * h['deferral_rate']:5.1f} %  "
                  f"precision {100 * h['acceptance_precision']:6.2f} %")


def residual_floor(model, launches):
    """Per arbiter, on the analytic trajectory: the certificate's residual (m/s) after the 8 cheap
    passes, after the network's prediction on top of them, and after the scene's 10 passes."""
    print(f"share of arbiters with residual under 0.0016 / 0.005 m/s ({launches} held-out launches x 180 steps):")
    for family in ("scenario2", "scenario3"):
        found = {"8 passes": [], "network": [], "10 passes": []}
        for launch in heldout_launches(family, launches, 0):
            world = World(launch.build())
            for _ in range(180):
                world.collide()
                world.prestep()
                arb = world.arbiters
                if arb.body1.shape[0]:
                    before = world.solve_state()
                    awake = np.ones(arb.body1.shape[0], np.bool_)
                    joints = np.ones(world.joints.body1.shape[0], np.bool_)
                    m_eff = 1.0 / (world.inv_mass[arb.body1] + world.inv_mass[arb.body2])
                    bodies = world.bodies
                    warm, previous = cheap_passes(arb, world.joints, bodies, model.spec.k_iterations, True, awake,
                                                  joints)
                    found["8 passes"].append(residuals(arb, awake, bodies) / m_eff)
                    features, scale, _ = featurise(arb, bodies, warm, previous, feature_args(world, model.spec))
                    predicted = mean_prediction(forward(model.packed, features), model.members, impulses(arb), scale,
                                                arb.count, arb.friction, awake)
                    apply_impulses(arb, awake, predicted, bodies)
                    found["network"].append(residuals(arb, awake, bodies) / m_eff)
                    world.set_solve_state(before)
                    iterate(arb, world.joints, bodies, world.iterations, True, awake, joints)
                    found["10 passes"].append(residuals(arb, awake, bodies) / m_eff)
                    world.set_solve_state(before)
                world.solver.solve(world)
                integrate_velocities(world.bodies, world.dt)
                world.step_count += 1
        for name, values in found.items():
            v = np.concatenate(values)
            print(f"  {family}  {name:<10} {100 * (v < 0.0016).mean():5.1f} % / {100 * (v < 0.005).mean():5.1f} %")


def run(args):
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = set(parts) - set(PARTS)
    if unknown or args.repeats < 1:
        print(f"error: --parts from {', '.join(PARTS)}; --repeats >= 1")
        return 2
    model = load_model(default_model_dir())
    if "pyramid" in parts:
        pyramid(model)
    if "cost" in parts:
        cost(model, args.repeats)
    if "http" in parts:
        http(args.repeats)
    if "loop" in parts:
        loop([f.strip() for f in args.families.split(",") if f.strip()])
    if "network" in parts:
        network_use(model)
    if "certificate" in parts:
        certificate_curve(model, args.launches)
        residual_floor(model, args.launches)
    return 0
