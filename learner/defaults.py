"""The shipped default model under learner/default_models/, one directory per method (box2d-lite
only: soft-step's learner was retired, docs/notes/2026-12-25-learned-start.md).

Rebuild it (data generation and training, seed 0, about a minute or two):

    python -m cli.main train --rebuild-default
"""
import os
import shutil
from pathlib import Path

from learner.atomic import fsync_dir, publish_dir, staging_dir

DEFAULT_MODELS = Path(__file__).resolve().parent / "default_models"
# The shipped model: K = 8 cheap passes with two rounds of contact-graph features, relu members
# (cheaper in the kernels than tanh), trained to convergence, the "quarter" compressor computed
# in float32; docs/DESIGN.md says why each. learner.train.CONFIG plus these.
DEFAULT_FEATURES = {"k_iterations": 8, "neighbours": True, "rounds": 2, "compress": "quarter32"}
DEFAULT_CONFIG = {"activation": "relu", "max_epochs": 100, "patience": 8,
                  # A tighter velocity cap than CONFIG's: looser ones let accepted stack impulses
                  # drift a chaotic scenario-2 rollout out of its envelope.
                  "velocity_cap": 0.0005}


def default_model_dir(method="box2d-lite"):
    """The shipped model directory for a method, or None if none ships."""
    path = DEFAULT_MODELS / method
    return path if (path / "model.json").is_file() else None


def shipped_methods():
    if not DEFAULT_MODELS.is_dir():
        return []
    return sorted(p.name for p in DEFAULT_MODELS.iterdir() if (p / "model.json").is_file())


def install_default_model(model, method="box2d-lite"):
    """Replace the shipped model directory for `method` with `model`, atomically."""
    target = DEFAULT_MODELS / method
    with staging_dir(DEFAULT_MODELS) as tmp:
        model.write_files(tmp)
        old = None
        if target.exists():
            old = DEFAULT_MODELS / f".old-{method}"
            shutil.rmtree(old, ignore_errors=True)
            os.rename(target, old)
        publish_dir(tmp, target)
        if old is not None:
            shutil.rmtree(old)
            fsync_dir(DEFAULT_MODELS)
    return target
