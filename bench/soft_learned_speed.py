"""Side-by-side timing of the soft-step learned and hybrid solvers: the one-call step
(learner/soft_fused.py) against the per-substep path (solve() each substep), interleaved, median
of the repeats, as ratios to soft-step itself (8 substeps).

    python -m bench.soft_learned_speed [--steps 60] [--repeats 7]
"""
import argparse
import time

import numpy as np

from engine.catalog import scene_dict
from engine.scene import scene_from_dict
from engine.hard_cases import SUITE, case_scene
from engine.world import World
from learner import soft_step
from learner.defaults import default_model_dir
from learner.model import load_model

SCENES = ("bomb_box", "bomb_stack", "bomb_pyramid", "tall_stack_20")


class PerSubstepLearned(soft_step.SoftStepLearnedSolver):
    run_substeps = None


class PerSubstepHybrid(soft_step.SoftStepHybridSolver):
    run_substeps = None


KINDS = {"soft-step": None, "learned per-substep": PerSubstepLearned,
         "learned one-call": soft_step.SoftStepLearnedSolver, "hybrid per-substep": PerSubstepHybrid,
         "hybrid one-call": soft_step.SoftStepHybridSolver}


def scene_of(name):
    by_label = {case.label: case for case in SUITE}
    if name in by_label:
        return case_scene(by_label[name], "soft-step")
    data = scene_dict(name)
    data["solver"] = {"method": "soft-step"}
    return scene_from_dict(data)


def us_per_step(scene, cls, model, steps):
    world = World(scene, solver=cls(scene, model)) if cls else World(scene)
    world.step(2)  # compiled and warm
    start = time.perf_counter()
    world.step(steps)
    return (time.perf_counter() - start) / steps * 1e6


def main(steps=60, repeats=7):
    model = load_model(default_model_dir("soft-step"))
    for name in SCENES:
        scene = scene_of(name)
        times = {kind: [] for kind in KINDS}
        for _ in range(repeats):  # interleaved, so a busy moment hits every kind alike
            for kind, cls in KINDS.items():
                times[kind].append(us_per_step(scene, cls, model, steps))
        median = {kind: float(np.median(t)) for kind, t in times.items()}
        base = median["soft-step"]
        print(f"{name:14s} " + "  ".join(f"{kind} {t:7.1f} ({t / base:4.1f}x)" for kind, t in median.items()),
              flush=True)


def _positive(text):
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError("must be at least 1")
    return value


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=_positive, default=60, help="timed steps per repeat (default 60)")
    parser.add_argument("--repeats", type=_positive, default=7, help="interleaved repeats; the median is shown (default 7)")
    args = parser.parse_args()
    main(args.steps, args.repeats)
