"""`hybrid-impulse train`: train a model ensemble and register it, or rebuild a shipped default.

    hybrid-impulse train --data data/default --registry data/registry
    hybrid-impulse train --rebuild-default        # regenerates the shipped default model
"""
import json
import time
from pathlib import Path

from learner.datagen import PRESETS, generate
from learner.dataset import load_dataset
from learner.defaults import DEFAULT_CONFIG, DEFAULT_FEATURES, install_default_model
from learner.features import FeatureSpec
from learner.registry import ModelRegistry
from learner.train import CONFIG, print_curve, print_summary, train_on_dataset


def add_arguments(parser):
    parser.add_argument("--data", help="dataset directory from `hybrid-impulse datagen`")
    parser.add_argument("--registry", default="data/registry", help="register the model here (default data/registry)")
    parser.add_argument("--activate", action="store_true", help="make it the registry's active model")
    parser.add_argument("--out", help="write the model directory here instead of into a registry")
    parser.add_argument("--config", default=None, help=f"JSON overrides of {json.dumps(CONFIG)}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rebuild-default", action="store_true",
                        help="regenerate the default data and rebuild learner/default_models/box2d-lite")


def run(args):
    try:
        config = json.loads(args.config) if args.config else {}
    except json.JSONDecodeError as exc:
        print(f"--config: not JSON ({exc})")
        return 2
    unknown = set(config) - set(CONFIG)
    if unknown:
        print(f"--config: unknown keys {sorted(unknown)} (known: {sorted(CONFIG)})")
        return 2
    started = time.time()
    if args.rebuild_default:
        data = generate(PRESETS["default"], FeatureSpec.from_dict(DEFAULT_FEATURES))
        model = train_on_dataset(data, {**DEFAULT_CONFIG, **config}, seed=args.seed)
        model.info["version"] = "box2d-lite-default"
        model.info["created"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        model.info["rebuild"] = "python -m cli.main train --rebuild-default"
        path = install_default_model(model)
    else:
        if not args.data:
            print("--data is required (or --rebuild-default)")
            return 2
        model = train_on_dataset(load_dataset(args.data), config, seed=args.seed)
        if args.out:
            model.info["version"] = Path(args.out).name
            path = model.save(Path(args.out).parent, Path(args.out).name)
        else:
            registry = ModelRegistry(Path(args.registry))
            version = registry.register(model)
            if args.activate:
                registry.activate(version)
            path = registry.path(version)
    print_curve(model)
    print_summary(model)
    size = sum(f.stat().st_size for f in Path(path).iterdir())
    print(f"wrote {path} ({size / 1024:.0f} KiB) in {time.time() - started:.0f} s")
    return 0
