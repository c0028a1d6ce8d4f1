"""The one-call learned steps against the separate calls, side by side in one process.

    python -m bench.learned_step_speed [scenes] [--repeats 7] [--steps 300] [--buffer]

Every world steps `steps` steps from its reset state, in turns (the order rotated each repeat
so neither caches nor other processes favour a row); CPU time, median of the repeats. Ratios
are to the one-call analytic step (box2d-lite 10 iterations); quote those, the machine is shared.
`--buffer` adds the hybrid with a deferral buffer, as the server runs it.
"""
import argparse
import statistics
import tempfile
import time
from pathlib import Path

from engine import World, load_scene
from learner.buffer import DeferralBuffer
from learner.defaults import default_model_dir
from learner.model import load_model
from learner.solvers import make_solver

SCENES = ("bomb_box", "bomb_stack", "bomb_pyramid", "pyramid_11")
FLUSH_STEPS = 60  # as service.learning.FLUSH_STEPS (learner does not import the service)


def _solver(kind, scene, model):
    if kind == "hybrid+buffer":
        buffer = DeferralBuffer(Path(tempfile.mkdtemp(prefix="one-call-bench-")) / "buffer.sqlite3")
        return make_solver("hybrid", scene, model=model, buffer=buffer, flush_steps=FLUSH_STEPS)
    return make_solver(kind, scene, model=model)


def _us_per_step(world, steps):
    world.reset()
    start = time.process_time()
    world.step(steps)
    return (time.process_time() - start) / steps * 1e6


def compare(name, model, kinds, repeats, steps):
    """{row: median us/step} for the analytic step and each kind's old and new path."""
    scene = load_scene(name)
    worlds = {"analytic": World(scene)}
    for kind in kinds:
        for path in ("separate", "one-call"):
            world = World(scene, solver=_solver(kind, scene, model))
            world.separate_calls = path == "separate"
            worlds[f"{kind} {path}"] = world
    for world in worlds.values():
        _us_per_step(world, steps)  # compile and warm up
    rows = list(worlds)
    times = {row: [] for row in rows}
    for r in range(repeats):
        shift = r % len(rows)
        for row in rows[shift:] + rows[:shift]:
            times[row].append(_us_per_step(worlds[row], steps))
    return {row: statistics.median(t) for row, t in times.items()}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", nargs="?", default=",".join(SCENES))
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--buffer", action="store_true")
    args = parser.parse_args(argv)
    model = load_model(default_model_dir("box2d-lite"))
    kinds = ("learned", "hybrid", "warm-start") + (("hybrid+buffer",) if args.buffer else ())
    for name in args.scenes.split(","):
        med = compare(name, model, kinds, args.repeats, args.steps)
        base = med["analytic"]
        print(f"{name}: analytic one-call step {base:.1f} us")
        for kind in kinds:
            old, new = med[f"{kind} separate"], med[f"{kind} one-call"]
            print(f"  {kind:13s} separate {old:6.1f} us = {old / base:4.2f}x   one-call {new:6.1f} us = "
                  f"{new / base:4.2f}x   one-call/separate {new / old:.2f}")


if __name__ == "__main__":
    main()
