"""Record teacher impulses from scene sweeps (`hybrid-impulse datagen`).

Each launch runs with the analytic solver. At every step, for every arbiter, it records the
pre-solve state the solver sees as contact-frame features (after the feature spec's K cheap
iterations), and the accumulated impulses after all the iterations (the teacher). Recording
does not change the trajectory: the K passes plus the remaining ones are the analytic solve.

    hybrid-impulse datagen --preset default --out data/default
    hybrid-impulse datagen --families scenario1,scenario2 --stride 1 --steps 300 --out data/full
"""
import json
import time

import numpy as np

from engine import World
from engine.progress import progress
from engine.solvers.box2d_lite import Box2DLiteSolver
from learner.dataset import assemble
from learner.features import COMPRESSORS, FeatureSpec, feature_args, gravity_dt, impulses
from learner.learned_step import cheap_passes, featurise
from learner.sweeps import FAMILIES, training_launches

# Recipes: what each family contributes. `stride` thins the x grid, `count` is the number of
# random launches, `max_rows` caps the rows kept per launch (a random subsample, seeded).
PRESETS = {
    # The shipped default model's data: small enough to regenerate inside a retrain.
    "default": {
        "steps": 180, "seed": 0,
        "families": {
            "scenario1": {"stride": 4}, "scenario2": {"stride": 8}, "scenario3": {"stride": 2, "max_rows": 1500},
            "random_box": {"count": 12}, "random_stack": {"count": 12},
        },
    },
    # The seed paper's full sweeps of scenarios 1 and 2 (x by 0.05) plus scenario 3.
    "full": {
        "steps": 300, "seed": 0,
        "families": {
            "scenario1": {"stride": 1}, "scenario2": {"stride": 1}, "scenario3": {"stride": 1, "max_rows": 6000},
            "random_box": {"count": 100}, "random_stack": {"count": 100},
        },
    },
    # A few launches, for tests.
    "tiny": {
        "steps": 90, "seed": 0,
        "families": {"scenario1": {"stride": 20}, "scenario2": {"stride": 40}},
    },
}


class TeacherRecorder:
    """A solver that is the analytic box2d-lite solve, recording every arbiter as it goes."""

    name = "teacher-recorder"

    def __init__(self, spec, teacher_iterations=None):
        """`teacher_iterations`: label with the impulses after this many passes from the same
        pre-solve state (a converged teacher) instead of the scene's own; the trajectory is
        still the scene's analytic one."""
        self.spec = spec
        self.teacher_iterations = teacher_iterations
        self.rows = []

    def solve(self, world):
        arb = world.arbiters
        n = arb.body1.shape[0]
        if n == 0:
            Box2DLiteSolver().solve(world)
            return None
        k = self.spec.k_iterations
        warm, previous = cheap_passes(arb, world.joints, world.bodies, k, world.accumulate_impulses,
                                      world.arbiter_awake, world.joint_awake)
        features, scale, m_eff = featurise(arb, world.bodies, warm, previous, feature_args(world, self.spec))
        pk = impulses(arb)
        label = None
        if self.teacher_iterations is not None and self.teacher_iterations != world.iterations:
            saved = world.solve_state()
            Box2DLiteSolver(self.teacher_iterations - k).solve(world)  # the awake arbiters' passes
            label = impulses(arb)
            world.set_solve_state(saved)
        Box2DLiteSolver(world.iterations - k).solve(world)
        self.rows.append(step_rows(world, gravity_dt(world), slice(None), features, pk,
                                   impulses(arb) if label is None else label, warm, scale, m_eff))
        return None


def step_rows(world, g_dt, index, features, pk, p_ref, warm, scale, m_eff):
    """One step's recorded rows (a dataset's arrays but `launch`) for the arbiters at `index`."""
    arb = world.arbiters
    n = arb.count[index].shape[0]
    return {"features": features[index], "pk": pk[index], "p_ref": p_ref[index], "warm": warm[index],
            "scale": scale[index], "m_eff": m_eff[index], "friction": arb.friction[index].copy(),
            "count": arb.count[index].copy(), "step": np.full(n, world.step_count + 1, dtype=np.int64),
            "g_dt": np.full(n, g_dt)}


def world_constants(scene):
    """What every launch of a dataset shares, and what a model's domain requires of a scene."""
    return {"method": scene.method, "dt": scene.dt, "gravity": list(scene.gravity),
            "iterations": scene.iterations}


def record_launch(scene, steps, spec, launch_index, max_rows=None, rng=None, teacher_iterations=None):
    """The rows of one launch (a dict of arrays)."""
    recorder = TeacherRecorder(spec, teacher_iterations)
    World(scene, solver=recorder).step(steps)
    if not recorder.rows:
        width = spec.size
        empty = {"features": np.zeros((0, width)), "pk": np.zeros((0, 4)), "p_ref": np.zeros((0, 4)),
                 "warm": np.zeros((0, 4)), "scale": np.zeros(0), "m_eff": np.zeros(0),
                 "friction": np.zeros(0), "count": np.zeros(0, np.int64), "step": np.zeros(0, np.int64),
                 "g_dt": np.zeros(0)}
        return launch_rows([empty], launch_index, None, rng)
    return launch_rows(recorder.rows, launch_index, max_rows, rng)


def launch_rows(recorded, launch_index, max_rows, rng):
    """One launch's recorded row blocks joined, subsampled (seeded) to at most max_rows, and
    tagged with the launch, so splits stay by launch."""
    rows = {key: np.concatenate([r[key] for r in recorded]) for key in recorded[0]}
    n = rows["features"].shape[0]
    if max_rows is not None and n > max_rows:
        keep = np.sort(rng.choice(n, size=max_rows, replace=False))
        rows = {key: value[keep] for key, value in rows.items()}
        n = max_rows
    rows["launch"] = np.full(n, launch_index, dtype=np.int64)
    return rows


def generate(recipe, spec=None, launch_fraction=1.0, show_progress=True):
    """A Dataset from a recipe (see PRESETS); `launch_fraction` keeps every k-th launch only."""
    spec = spec or FeatureSpec()
    started = time.time()
    launches = []
    for family, options in recipe["families"].items():
        launches += training_launches(family, stride=options.get("stride", 1),
                                      count=options.get("count", 0), seed=recipe.get("seed", 0))
    if launch_fraction < 1.0:
        every = max(1, int(round(1.0 / launch_fraction)))
        launches = launches[::every]
    rng = np.random.default_rng(recipe.get("seed", 0))
    parts = []
    world = None
    for index, launch in enumerate(progress(launches, desc="datagen", enabled=show_progress)):
        max_rows = recipe["families"][launch.family].get("max_rows")
        scene = launch.build()
        constants = world_constants(scene)
        if world is not None and constants != world:
            raise ValueError(f"{launch.label}: time step, gravity, iterations or method differ from the other launches")
        world = constants
        parts.append(record_launch(scene, recipe["steps"], spec, index, max_rows, rng,
                                   recipe.get("teacher_iterations")))
    return assemble(parts, recipe, launch_fraction, spec, world, [l.to_dict() for l in launches], started)


def recipe_from_args(args):
    recipe = json.loads(json.dumps(PRESETS[args.preset]))
    if args.families:
        names = [f.strip() for f in args.families.split(",") if f.strip()]
        unknown = [f for f in names if f not in FAMILIES]
        if unknown:
            raise SystemExit(f"--families: unknown {', '.join(unknown)} (known: {', '.join(FAMILIES)})")
        recipe["families"] = {f: recipe["families"].get(f, {"stride": 1, "count": 20}) for f in names}
    for family in recipe["families"].values():
        if args.stride is not None:
            family["stride"] = args.stride
        if args.random is not None and "count" in family:
            family["count"] = args.random
    if args.steps is not None:
        recipe["steps"] = args.steps
    if args.seed is not None:
        recipe["seed"] = args.seed
    if args.teacher_iterations is not None:
        recipe["teacher_iterations"] = args.teacher_iterations
    return recipe


def add_arguments(parser):
    parser.add_argument("--preset", choices=sorted(PRESETS), default="default",
                        help="a built-in recipe (default: the shipped model's data)")
    parser.add_argument("--families", help=f"comma-separated subset of: {', '.join(FAMILIES)}")
    parser.add_argument("--stride", type=int, help="keep every STRIDE-th launch of the x grid")
    parser.add_argument("--random", type=int, help="number of launches of each random family")
    parser.add_argument("--steps", type=int, help="steps per launch")
    parser.add_argument("--seed", type=int, help="seed of the random launches and row subsampling")
    parser.add_argument("--k", type=int, default=2, help="cheap analytic iterations before the features (default 2)")
    parser.add_argument("--teacher-iterations", type=int,
                        help="label with the impulses after this many passes (a converged teacher; default: the scene's)")
    parser.add_argument("--no-neighbours", action="store_true", help="leave out the contact-graph features")
    parser.add_argument("--rounds", type=int, default=1, choices=(1, 2),
                        help="rounds of contact-graph aggregation (2: balance and second-hop features)")
    parser.add_argument("--compress", default="asinh", choices=sorted(COMPRESSORS),
                        help="how features are compressed before standardising (default asinh; the shipped "
                             "model's: quarter32)")
    parser.add_argument("--out", required=True, help="dataset directory to create")


def run(args):
    if args.k < 0 or (args.steps is not None and args.steps < 1) or (args.stride is not None and args.stride < 1):
        print("error: --k must be >= 0, --steps and --stride >= 1")
        return 2
    recipe = recipe_from_args(args)
    spec = FeatureSpec(k_iterations=args.k, neighbours=not args.no_neighbours, rounds=args.rounds,
                       compress=args.compress)
    data = generate(recipe, spec)
    data.save(args.out)
    families = data.families()
    counts = {f: int((families == f).sum()) for f in recipe["families"]}
    print(f"wrote {len(data)} arbiter-steps from {len(data.manifest['launches'])} launches to {args.out} "
          f"in {data.manifest['seconds']} s: {counts}")
    return 0
