"""Teacher data and training for the `soft-step` learner (`hybrid-impulse train --rebuild-default
--method soft-step` records and trains the shipped model).

SoftTeacherRecorder is the analytic substep solve plus a snapshot of every awake arbiter's
features (learner/soft_features.py) and of the impulses the solve gave; the trajectory is the
plain soft-step one.
"""
import time

import numpy as np

from engine.catalog import solver_scene
from engine.progress import progress
from engine.solvers import soft_step
from engine.world import World
from learner.dataset import assemble
from learner.datagen import launch_rows, step_rows, world_constants
from learner.defaults import install_default_model
from learner.features import impulses
from learner.soft_features import METHOD, SoftFeatureSpec, gravity_h, soft_features, teacher_options
from learner.sweeps import training_launches
from learner.train import train_on_dataset


class SoftTeacherRecorder:
    """The analytic soft solve of each substep, recording every awake arbiter as it goes."""

    name = "soft-teacher-recorder"

    def __init__(self, spec):
        self.spec = spec
        self.rows = []

    def solve(self, world):
        arb, awake = world.arbiters, world.arbiter_awake
        if not awake.any():
            soft_step.solve_contacts(world)
            return None
        features, pk, scale, m_eff, _ = soft_features(world, self.spec, awake)
        warm = impulses(arb)
        soft_step.solve_contacts(world)
        self.rows.append(step_rows(world, gravity_h(world), np.flatnonzero(awake), features, pk, impulses(arb),
                                   warm, scale, m_eff))
        return None


# Hard cases the default data includes, as catalog scenes and their parameters (the rest of
# bench/hard_cases.py's suite stays held out).
TRAINED_HARD_CASES = {"tall_stack_20": {"gap": 0.0}, "heavy_on_light_100": {}, "heavy_plank_200": {},
                      "bullet_50": {}, "overlap_25": {}, "plates_5": {}}

PRESETS = {
    # The shipped default soft-step model's data: about a minute to record.
    "default": {
        "steps": 180, "seed": 0, "max_rows": 1200,
        "families": {"scenario1": {"stride": 10}, "scenario2": {"stride": 20},
                     "scenario3": {"stride": 7}, "random_box": {"count": 6},
                     "random_stack": {"count": 6}},
        "hard_cases": list(TRAINED_HARD_CASES), "hard_steps": 300,
    },
    # A few launches, for tests.
    "tiny": {
        "steps": 60, "seed": 0, "max_rows": 400,
        "families": {"scenario1": {"stride": 40}, "scenario2": {"stride": 80}},
        "hard_cases": ["tall_stack_20"], "hard_steps": 60,
    },
}


def record(scene, steps, spec, launch_index, max_rows, rng):
    """The rows of one soft-step launch, subsampled (seeded) to at most max_rows."""
    recorder = SoftTeacherRecorder(spec)
    World(scene, solver=recorder).step(steps)
    if not recorder.rows:
        raise ValueError(f"{scene.name}: no contacts to record")
    return launch_rows(recorder.rows, launch_index, max_rows, rng)


def generate(recipe, spec=None, show_progress=False):
    """A Dataset (learner/dataset.py) of soft-step teacher rows from a recipe (see PRESETS)."""
    spec = spec or SoftFeatureSpec()
    started = time.time()
    jobs = []  # (launch description, scene, steps)
    for family, options in recipe["families"].items():
        for launch in training_launches(family, stride=options.get("stride", 1),
                                        count=options.get("count", 0), seed=recipe["seed"]):
            jobs.append((launch.to_dict(), solver_scene(launch.scene, METHOD, None, dict(launch.params) or None),
                         recipe["steps"]))
    for label in recipe.get("hard_cases", ()):
        params = TRAINED_HARD_CASES[label]
        jobs.append(({"family": "hard", "scene": label, "params": dict(params)},
                     solver_scene(label, METHOD, None, params), recipe["hard_steps"]))
    rng = np.random.default_rng(recipe["seed"])
    parts, world = [], None
    for index, (_, scene, steps) in enumerate(progress(jobs, desc="datagen soft-step", enabled=show_progress)):
        constants = {**world_constants(scene), "soft_step": teacher_options(scene)}
        if world is not None and constants != world:
            raise ValueError(f"{scene.name}: world constants differ from the other launches")
        world = constants
        parts.append(record(scene, steps, spec, index, recipe.get("max_rows"), rng))
    return assemble(parts, recipe, 1.0, spec, world, [job[0] for job in jobs], started)


def train(data, config=None, seed=0, show_progress=True):
    """A soft-step model from a soft-step Dataset: learner/train.py's loop, gate calibration and
    per-family report, with the soft-step feature spec and teacher options recorded."""
    info = {"data": {"recipe": data.manifest["recipe"], "rows": len(data),
                     "launches": len(data.manifest["launches"]), "split_seed": seed,
                     "created": data.manifest.get("created")},
            "soft_step": {"options": data.manifest["world"]["soft_step"],
                          "tolerance": "absolute term |g| h (substep)", "base": "isolated solve of each arbiter"}}
    return train_on_dataset(data, config, seed, show_progress=show_progress,
                            spec=SoftFeatureSpec.from_dict(data.manifest["features"]), info=info)


def rebuild_default(config=None, seed=0):
    """Regenerate the default data and rebuild learner/default_models/soft-step; returns
    (model, directory)."""
    data = generate(PRESETS["default"], show_progress=True)
    model = train(data, {**DEFAULT_CONFIG, **(config or {})}, seed=seed)
    model.info["version"] = "soft-step-default"
    model.info["created"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    model.info["rebuild"] = "python -m cli.main train --rebuild-default --method soft-step"
    return model, install_default_model(model, METHOD)


# The shipped soft-step model's training configuration (learner.train.CONFIG plus these).
DEFAULT_CONFIG = {"hidden": [16, 16], "max_epochs": 25}
