"""The analytic methods a scene can ask for in its "solver" block, by name."""
from engine.solvers.box2d_lite import Box2DLiteSolver


def analytic_solver(scene):
    """The analytic contact solver for the scene's method."""
    method = scene.method
    if method == "box2d-lite":
        return Box2DLiteSolver()
    raise ValueError(f"unknown solver method {method!r}")
