"""The analytic methods a scene can ask for in its "solver" block, by name.

A method owns the step after collide (`advance(world)`), says how far ahead contacts are
created (`contact_margins(world)`) and provides its analytic contact solve
(`default_solver()`), the part a learned solver may replace (docs/SOLVER-INTERFACE.md).
"""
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
