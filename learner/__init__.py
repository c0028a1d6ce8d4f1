"""The learned contact solver: data, features, the model ensemble, the gate, the buffer, retraining.

Importing `learner` (or its solvers, registry and buffer) never imports torch; only training
(learner.train, learner.retrain) does.
"""
from pathlib import Path

import engine
from engine.kernel_cache import drop_stale_caches

# Before any kernel loads from its cache: the learner's kernels call the engine's.
drop_stale_caches(Path(__file__).parent, [Path(__file__).parent, Path(engine.__file__).parent])
