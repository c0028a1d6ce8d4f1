"""The analytic methods a scene can ask for in its "solver" block, by name (each an
engine/protocols.Method)."""
from engine.solvers.box2d_lite_method import Box2DLiteMethod
from engine.solvers.soft_step import SoftStepMethod

METHODS = {
    "box2d-lite": Box2DLiteMethod,
    "soft-step": SoftStepMethod,
}


def method_for(scene):
    """A fresh method object for the scene's method (one per world: it may keep stage data)."""
    method = scene.method
    if method not in METHODS:
        raise ValueError(f"unknown solver method {method!r}")
    return METHODS[method](scene)


def analytic_solver(scene):
    """The analytic contact solver for the scene's method (and its work-saving options)."""
    return method_for(scene).default_solver()
