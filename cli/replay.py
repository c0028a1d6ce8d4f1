"""Run a scene and write its trajectory as impulse-scene/1, one frame per step.

    hybrid-impulse replay pyramid_11 --steps 600 --out pyramid.json.gz
"""
import json
import math
import sys

from engine import load_scene
from engine.replay import replay
from engine.scene import SceneError, scene_from_dict, write_json


def add_arguments(parser):
    parser.add_argument("scene", help="a built-in scene name (e.g. pyramid_11) or a scene file")
    parser.add_argument("--steps", type=int, default=600, help="steps to run (default 600)")
    parser.add_argument("--out", help="write the trajectory here (.json or .json.gz); default: a summary on stdout")
    parser.add_argument("--params", default=None, help='JSON object of scene parameters, e.g. \'{"x": -2.5}\'')
    parser.add_argument("--certify", action="store_true",
                        help="box2d-lite's certified solve (the scene's solver block with \"certify\": true); each "
                             "frame then has the step's passes and uncertified arbiters")
    add_solver_arguments(parser)


def add_solver_arguments(parser):
    """Solver choice; the learned and hybrid solvers come from the learner package."""
    parser.add_argument("--solver", choices=["analytic", "learned", "hybrid"], default="analytic")
    parser.add_argument("--model", default=None, help="model directory (default: the shipped default model)")
    parser.add_argument("--model-k", type=int, default=None,
                        help="use the registered model with this many analytic passes before the network "
                             "(the registry of --data-dir; `bench k-curve --register` puts them there)")
    parser.add_argument("--data-dir", default=None, help="the service's data directory, for --model-k "
                                                         "(default: hybrid-impulse serve's)")


def make_solver(args, scene):
    if args.solver == "analytic":
        return None
    from learner.factory import solver_for_cli

    if args.model_k is None:
        return solver_for_cli(args.solver, scene, args.model)
    if args.model is not None:
        raise SystemExit("give --model or --model-k, not both")
    from learner.registry import ModelRegistry
    from service.settings import default_data_dir, models_dir

    registry = ModelRegistry(models_dir(args.data_dir or default_data_dir()))
    version = registry.version_for_k(scene.method, args.model_k)
    if version is None:
        raise SystemExit(f"--model-k: no registered {scene.method} model with K = {args.model_k} "
                         f"in {registry.root}")
    return solver_for_cli(args.solver, scene, registry.path(version))


def run(args):
    if args.steps < 0:
        print("--steps: must be at least 0", file=sys.stderr)
        return 2
    try:
        params = json.loads(args.params) if args.params else None
        scene = load_scene(args.scene, params)
        if args.certify:
            data = scene.to_dict()
            data["solver"] = {**data.get("solver", {}), "certify": True}
            scene = scene_from_dict(data)
    except (SceneError, json.JSONDecodeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    data = replay(scene, args.steps, make_solver(args, scene), show_progress=True)
    if args.out:
        write_json(data, args.out)
        print(f"wrote {args.steps} frames of {scene.name} to {args.out}")
    else:
        last = data["frames"][-1] if data["frames"] else None
        print(json.dumps({"scene": scene.name, "steps": args.steps,
                          "contacts": last["contacts"] if last else 0,
                          "finite": all(math.isfinite(v) for xy in last["position"] for v in xy) if last else True}))
    return 0
