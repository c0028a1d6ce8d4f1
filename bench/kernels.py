"""The learned contact solve at one state, by part, inside compiled loops (notes section 10.1's protocol).

    python -m bench.kernels [--scene pyramid_11] [--steps 60] [--calls 1000] [--repeats 9]

The scene steps `steps` analytic steps, then collides and pre-steps once; that state (the
impulses and velocities a contact solve changes) is restored before every call. Each row runs
`calls` calls inside one numba loop (no dispatch per call), rows in turns with the order rotated
each repeat; medians, the restore loop's time subtracted. Ratios are to the 10 analytic passes:
quote those, the machine is shared.
"""
import argparse
import statistics
import time

import numba
import numpy as np

from engine import World, load_scene
from engine.solvers.box2d_lite import iterate
from learner import fused
from learner.defaults import default_model_dir
from learner.features import COMPRESSORS, _extract, gravity_dt, gravity_dt_vector
from learner.model import load_model

# Rows: what each code runs after the restore.
ROWS = ("10 passes", "K passes", "K passes + features", "K passes + features + forward",
        "learned, 1 member", "learned, 5 members")


@numba.njit(cache=True)
def _restore(arb, pn, pt, pnb, vel0, angvel0, vel, angvel):
    arb.pn[:] = pn
    arb.pt[:] = pt
    arb.pnb[:] = pnb
    vel[:] = vel0
    angvel[:] = angvel0


@numba.njit(cache=True)
def _loop(row, calls, arb, jt, vel, angvel, inv_mass, inv_inertia, pn, pt, pnb, vel0, angvel0, awake, joint_awake,
          k, g_dt, neighbours, rounds, mode, g_vec, n_features, layers, layer_biases, activation, width):
    n = arb.body1.shape[0]
    for _ in range(calls):
        _restore(arb, pn, pt, pnb, vel0, angvel0, vel, angvel)
        if row == 0:
            iterate(arb, jt, vel, angvel, inv_mass, inv_inertia, 10, True, awake, joint_awake)
        elif row == 1:
            fused._cheap_iterations(arb, jt, vel, angvel, inv_mass, inv_inertia, k, True, awake, joint_awake)
        elif row == 2:
            warm, previous = fused._cheap_iterations(arb, jt, vel, angvel, inv_mass, inv_inertia, k, True, awake,
                                                     joint_awake)
            features = np.zeros((n, n_features))
            scale = np.empty(n)
            m_eff = np.empty(n)
            _extract(arb, vel, angvel, inv_mass, inv_inertia, warm, previous, g_dt, neighbours, rounds, mode, g_vec,
                     features, scale, m_eff)
        elif row == 3:
            fused._featurise_and_forward(arb, jt, vel, angvel, inv_mass, inv_inertia, k, True, awake, joint_awake,
                                         g_dt, neighbours, rounds, mode, g_vec, n_features, layers, layer_biases,
                                         activation, 1, width)
        elif row >= 4:
            members = 1 if row == 4 else 5
            fused._learned_kernel(arb, jt, vel, angvel, inv_mass, inv_inertia, k, True, awake, joint_awake, g_dt,
                                  neighbours, rounds, mode, g_vec, n_features, layers, layer_biases,
                                  activation, members, width)


def prepared(scene, steps):
    world = World(load_scene(scene))
    world.step(steps)
    world.collide()
    world.prestep()
    return world


def measure(model, scene="pyramid_11", steps=60, calls=1000, repeats=9, rows=range(len(ROWS))):
    """{row name: median us per call, restore subtracted}, and the arbiter count."""
    world = prepared(scene, steps)
    arb = world.arbiters
    spec, packed = model.spec, model.packed
    saved = (arb.pn.copy(), arb.pt.copy(), arb.pnb.copy(), world.vel.copy(), world.angvel.copy())
    args = (arb, world.joints, world.vel, world.angvel, world.inv_mass, world.inv_inertia) + saved + (
        np.ones(arb.body1.shape[0], np.bool_), np.ones(world.joints.body1.shape[0], np.bool_),
        spec.k_iterations, gravity_dt(world), spec.neighbours, spec.rounds, COMPRESSORS[spec.compress],
        gravity_dt_vector(world), spec.size, packed.layers, packed.layer_biases,
        packed.activation, packed.width)
    codes = [-1] + list(rows)
    for code in codes:
        _loop(code, 10, *args)  # compile and warm up
    times = {code: [] for code in codes}
    for r in range(repeats):
        shift = r % len(codes)
        for code in codes[shift:] + codes[:shift]:
            start = time.perf_counter()
            _loop(code, calls, *args)
            times[code].append((time.perf_counter() - start) / calls * 1e6)
    restore = statistics.median(times[-1])
    return {ROWS[c]: statistics.median(times[c]) - restore for c in rows}, arb.body1.shape[0]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=None, help="model directory (default: the shipped box2d-lite model)")
    parser.add_argument("--scene", default="pyramid_11")
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--calls", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=9)
    args = parser.parse_args(argv)
    if args.steps < 0 or args.calls < 1 or args.repeats < 1:
        parser.error("--steps must be >= 0, --calls and --repeats >= 1")
    model = load_model(args.model or default_model_dir("box2d-lite"))
    med, n = measure(model, args.scene, args.steps, args.calls, args.repeats)
    base = med[ROWS[0]]
    print(f"{args.scene} after {args.steps} steps: {n} arbiters, K = {model.spec.k_iterations}")
    for name, us in med.items():
        print(f"  {name:32s} {us:7.2f} us = {us / base:4.2f}x")


if __name__ == "__main__":
    main()
