"""Where a world's contact points are, and who solved each: for the viewer's colouring."""
import numpy as np

from learner.gate import ACCEPTED, CONVERGED


def contact_points(world):
    """[{"position": [x, y], "kind": analytic | learned | converged | deferred | asleep}] of the last step."""
    arb = world.arbiters
    n = arb.body1.shape[0]
    solver_kind = getattr(world.solver, "kind", "analytic")
    kinds = np.full(n, "learned" if solver_kind == "learned" else "analytic", dtype=object)
    decisions = getattr(world.solver, "last_decisions", None)
    if solver_kind == "hybrid" and decisions is not None and len(decisions) == n:
        decisions = np.asarray(decisions)
        kinds = np.where(decisions == ACCEPTED, "learned",
                         np.where(decisions == CONVERGED, "converged", "deferred")).astype(object)
    awake = getattr(world, "arbiter_awake", None)
    if awake is not None and len(awake) == n:
        kinds[~awake] = "asleep"
    points = []
    for a in range(n):
        for c in range(int(arb.count[a])):
            points.append({"position": arb.position[a, c].tolist(), "kind": kinds[a]})
    return points
