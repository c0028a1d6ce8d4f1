"""The analytic methods a scene can ask for in its "solver" block, by name."""
from engine.solvers.adaptive import DEFAULT_MIN_ITERATIONS, DEFAULT_TOLERANCE_FACTOR, AdaptiveSolver
from engine.solvers.box2d_lite import Box2DLiteSolver


def analytic_solver(scene):
    """The analytic contact solver for the scene's method (and its work-saving options)."""
    method = scene.method
    options = scene.solver
    if method == "box2d-lite":
        if options.get("adaptive"):
            return AdaptiveSolver(
                min_iterations=options.get("adaptive_min_iterations", DEFAULT_MIN_ITERATIONS),
                tolerance_factor=options.get("adaptive_tolerance_factor", DEFAULT_TOLERANCE_FACTOR),
            )
        return Box2DLiteSolver()
    raise ValueError(f"unknown solver method {method!r}")
