"""The solver for a kind ("analytic", "learned", "hybrid", "warm-start") and a scene."""
from pathlib import Path

from learner.defaults import default_model_dir
from learner.model import load_model
from learner.solvers import FEATURE_METHOD, KINDS, HybridSolver, LearnedSolver, WarmStartSolver


def make_solver(kind, scene, model=None, buffer=None, scene_label=None, **options):
    """A solver for World(scene, solver=...), or None for "analytic" (the world's own).

    `model` may be a ModelRegistry: the registry's model for the scene's method is used. The
    learned solvers serve box2d-lite scenes; the hybrid over another method's scene is that
    method's analytic solve, every arbiter deferred as `method_mismatch`.

    `options` go to the solver: the hybrid's threshold / velocity_cap / certificate (to move its
    gate) and cases_per_second (its buffer budget; call its flush() when a request is done), the
    learned solver's members, the warm-start solver's iterations (e.g. 2)."""
    if kind == "analytic":
        return None
    if hasattr(model, "load_for_method"):  # a ModelRegistry: its model for the scene's method
        model = model.load_for_method(scene.method)
    if kind == "hybrid":
        return HybridSolver(scene, model, buffer=buffer, scene_label=scene_label, **options)
    if kind in ("learned", "warm-start") and scene.method != FEATURE_METHOD:
        raise ValueError(f"the {kind} solver serves {FEATURE_METHOD} scenes, not {scene.method!r}")
    if kind == "learned":
        return LearnedSolver(scene, model, **options)
    if kind == "warm-start":
        return WarmStartSolver(scene, model, **options)
    raise ValueError(f"unknown solver kind {kind!r} (known: {', '.join(KINDS)})")


def solver_for_cli(kind, scene, model_path=None):
    """For `hybrid-impulse replay --solver learned|hybrid`: the model at model_path or the shipped one."""
    path = Path(model_path) if model_path else default_model_dir(scene.method)
    model = load_model(path) if path is not None and path.exists() else None
    if kind == "learned" and model is None:
        raise SystemExit(f"no model for method {scene.method!r}" + (f" at {path}" if path else ""))
    return make_solver(kind, scene, model=model)
