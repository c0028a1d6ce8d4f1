"""`hybrid-impulse bench certified`: the certified solve against the plain passes to the same certificate.

Per family (held-out bombed pyramids and stacks, steps 0-180; pyramid_11, steps 0-600;
tall_stack_20, steps 0-300) and side by side in one run, taking turns repeat by repeat:

  10 passes        box2d-lite as the original (not certified: the accuracy it gives up is in
                   `hybrid-impulse bench speed-vs-error`)
  plain certified  box2d-lite's plain lane passes until every arbiter meets the certificate
                   (this module's kernel: the same check as the engine's, run when no arbiter moved
                   by its tolerance in a pass)
  certified        the engine's certified solve (engine/solvers/certified.py: the same passes, each
                   followed by a nonsmooth conjugate gradient step)

Each certified configuration follows its own certified trajectory. Rows: microseconds per step
(median over repeats), passes per step, steps that ended uncertified at the cap (1000 passes),
and the ratio to the certified solve.
"""
import json
import statistics
import time

import numba
import numpy as np

from engine import World
from engine.catalog import scene_dict
from engine.integrate import integrate_velocities
from engine.progress import progress
from engine.scene import scene_from_dict
from engine.solvers.box2d_lite import lane_pass, scheduled_lanes, unpack_impulses
from engine.solvers.certified import (CERTIFICATE, DEFAULT_MAX_PASSES, certificate_limits, certificate_scale,
                                      lane_limits, lane_uncertified)
from engine.solvers.whole_step import collide_phase, unpack
from learner.sweeps import heldout_launches

CONFIGS = ("10 passes", "plain certified", "certified")


@numba.njit(cache=True)
def plain_certified_passes(arb, bodies, g_dt, max_passes):
    """Plain lane passes over every arbiter until all are certified (checked as the engine's
    certified solve checks: before the first pass and after any pass that moved no arbiter by
    its tolerance), at most max_passes; returns (passes, uncertified). No joints (the families
    have none)."""
    members, pairs, consts, impulses = scheduled_lanes(arb, bodies, np.ones(arb.body1.shape[0], np.bool_))
    limits = lane_limits(members, certificate_limits(arb, bodies.inv_mass, g_dt, CERTIFICATE))
    previous = np.empty_like(impulses)
    passes = 0
    uncertified = lane_uncertified(members, pairs, consts, impulses, bodies.vel, bodies.angvel, limits)
    while uncertified != 0 and passes < max_passes:
        previous[:] = impulses
        lane_pass(members, pairs, consts, impulses, bodies.vel, bodies.angvel, True)
        passes += 1
        moved = False
        for g in range(members.shape[0]):
            for l in range(members.shape[1]):
                change2 = 0.0
                for r in range(4):
                    d = impulses[g, r * members.shape[1] + l] - previous[g, r * members.shape[1] + l]
                    change2 += d * d
                moved |= change2 >= limits[g, l] * limits[g, l]
        if not moved or passes == max_passes:
            uncertified = lane_uncertified(members, pairs, consts, impulses, bodies.vel, bodies.angvel, limits)
    unpack_impulses(members, impulses, arb)
    return passes, uncertified


@numba.njit(cache=True, nogil=True)
def plain_certified_step(t, max_passes):
    """The one-call box2d-lite step (whole_step.collide_phase) with plain certified passes."""
    s = unpack(t)
    store, arb = collide_phase(*s)
    passes, uncertified = plain_certified_passes(arb, s.bodies, certificate_scale(s.gx, s.gy, s.dt), max_passes)
    integrate_velocities(s.bodies, s.dt)
    return store, passes, uncertified


class PlainCertifiedSolver:
    """A WholeStepSolver for the comparison: plain passes to the certificate."""

    name = "plain-certified"

    def whole_step(self, world, method):
        store, passes, uncertified = plain_certified_step(method.step_inputs(world), DEFAULT_MAX_PASSES)
        world.set_flat_arbiters(store)
        return {"passes": int(passes), "uncertified": int(uncertified)}


def families(launches):
    """{family: [(label, scene dict, steps)]}."""
    out = {}
    for family, scene in (("scenario3", "bomb_pyramid"), ("scenario2", "bomb_stack")):
        out[scene] = [(l.label, scene_dict(l.scene, dict(l.params)), 180) for l in heldout_launches(family, launches)]
    out["pyramid_11"] = [("pyramid_11", scene_dict("pyramid_11"), 600)]
    out["tall_stack_20"] = [("tall_stack_20", scene_dict("tall_stack_20"), 300)]
    return out


def make_world(config, data):
    data = dict(data)
    if config == "10 passes":
        return World(scene_from_dict(data))
    data["solver"] = {"method": "box2d-lite", "certify": True}
    scene = scene_from_dict(data)
    return World(scene, solver=PlainCertifiedSolver() if config == "plain certified" else None)


def measure(launches, repeats):
    """Rows per family and configuration, timed in turns."""
    rows = []
    for name, group in progress(list(families(launches).items()), desc="bench certified"):
        worlds = {c: [(make_world(c, data), steps) for _, data, steps in group] for c in CONFIGS}
        samples = {c: [] for c in CONFIGS}
        passes = {c: [] for c in CONFIGS}
        uncertified = {c: 0 for c in CONFIGS}
        for repeat in range(repeats + 1):  # repeat 0 is the warm-up (compilation)
            for c in CONFIGS:
                elapsed, count = 0.0, 0
                for world, steps in worlds[c]:
                    world.reset()
                    for _ in range(steps):
                        start = time.perf_counter()
                        stats = world.step()
                        elapsed += time.perf_counter() - start
                        if repeat == 1:
                            passes[c].append(stats.get("passes", world.iterations) if stats else world.iterations)
                            uncertified[c] += bool(stats and stats.get("uncertified"))
                    count += steps
                if repeat:
                    samples[c].append(elapsed / count * 1e6)
        base = np.array(samples["certified"])
        for c in CONFIGS:
            rows.append({"family": name, "config": c, "us_per_step": statistics.median(samples[c]),
                         "x_certified": float(np.median(np.array(samples[c]) / base)),
                         "passes_per_step": float(np.mean(passes[c])),
                         "uncertified_steps": uncertified[c], "steps": len(passes[c]),
                         "launches": [label for label, _, _ in group]})
    return rows


def add_arguments(parser):
    parser.add_argument("--launches", type=int, default=4, help="held-out launches per bombed family (default 4)")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats; medians are reported (default 5)")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")


def run(args):
    rows = measure(args.launches, args.repeats)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'family':<15}{'config':<17}{'us/step':>9}{'x certified':>13}{'passes/step':>13}{'uncertified steps':>19}")
    for r in rows:
        print(f"{r['family']:<15}{r['config']:<17}{r['us_per_step']:>9.1f}{r['x_certified']:>13.2f}"
              f"{r['passes_per_step']:>13.1f}{r['uncertified_steps']:>12d} of {r['steps']}")
    print("(10 passes: not certified; plain certified: the same certificate with plain passes; each certified "
          "configuration on its own trajectory)")
    return 0
