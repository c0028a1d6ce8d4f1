"""The `box2d-lite` contact solve: sequential impulses with accumulated clamping.

This is step 5 of the step: a fixed number of passes over every arbiter (in body-index
order) and then every joint. It is inherently sequential, so it lives in one numba kernel.
"""
import numba
import numpy as np

from engine.integrate import integrate_velocities
from engine.joints import apply_joint_impulse


@numba.njit(cache=True)
def apply_contact_impulses(arb, a, vel, angvel, inv_mass, inv_inertia, accumulate_impulses):
    """One pass over the contacts of arbiter a: normal impulse, then friction, per point."""
    b1 = arb.body1[a]
    b2 = arb.body2[a]
    im1, im2 = inv_mass[b1], inv_mass[b2]
    ii1, ii2 = inv_inertia[b1], inv_inertia[b2]
    nx, ny = arb.normal[a, 0], arb.normal[a, 1]
    tx, ty = ny, -nx
    for c in range(arb.count[a]):
        r1x, r1y = arb.r1[a, c, 0], arb.r1[a, c, 1]
        r2x, r2y = arb.r2[a, c, 0], arb.r2[a, c, 1]

        # Relative velocity at the contact: v2 + w2 x r2 - v1 - w1 x r1.
        dvx = ((vel[b2, 0] - angvel[b2] * r2y) - vel[b1, 0]) + angvel[b1] * r1y
        dvy = ((vel[b2, 1] + angvel[b2] * r2x) - vel[b1, 1]) - angvel[b1] * r1x
        vn = dvx * nx + dvy * ny
        dpn = arb.mass_n[a, c] * (-vn + arb.bias[a, c])
        if accumulate_impulses:
            pn0 = arb.pn[a, c]
            arb.pn[a, c] = max(pn0 + dpn, 0.0)
            dpn = arb.pn[a, c] - pn0
        else:
            dpn = max(dpn, 0.0)
        px, py = dpn * nx, dpn * ny
        vel[b1, 0] -= im1 * px
        vel[b1, 1] -= im1 * py
        angvel[b1] -= ii1 * (r1x * py - r1y * px)
        vel[b2, 0] += im2 * px
        vel[b2, 1] += im2 * py
        angvel[b2] += ii2 * (r2x * py - r2y * px)

        dvx = ((vel[b2, 0] - angvel[b2] * r2y) - vel[b1, 0]) + angvel[b1] * r1y
        dvy = ((vel[b2, 1] + angvel[b2] * r2x) - vel[b1, 1]) - angvel[b1] * r1x
        vt = dvx * tx + dvy * ty
        dpt = arb.mass_t[a, c] * (-vt)
        if accumulate_impulses:
            max_pt = arb.friction[a] * arb.pn[a, c]
            pt0 = arb.pt[a, c]
            arb.pt[a, c] = max(-max_pt, min(pt0 + dpt, max_pt))
            dpt = arb.pt[a, c] - pt0
        else:
            max_pt = arb.friction[a] * dpn
            dpt = max(-max_pt, min(dpt, max_pt))
        px, py = dpt * tx, dpt * ty
        vel[b1, 0] -= im1 * px
        vel[b1, 1] -= im1 * py
        angvel[b1] -= ii1 * (r1x * py - r1y * px)
        vel[b2, 0] += im2 * px
        vel[b2, 1] += im2 * py
        angvel[b2] += ii2 * (r2x * py - r2y * px)


@numba.njit(cache=True)
def iterate(arb, jt, vel, angvel, inv_mass, inv_inertia, iterations, accumulate_impulses, solve_mask):
    """`iterations` passes of sequential impulses over the arbiters in solve_mask and all joints.

    Arbiters outside the mask keep the impulses already applied (a learned solver's accepted
    predictions) and are left alone, so the rest converge around them.
    """
    n_arb = arb.body1.shape[0]
    n_joint = jt.body1.shape[0]
    for _ in range(iterations):
        for a in range(n_arb):
            if solve_mask[a]:
                apply_contact_impulses(arb, a, vel, angvel, inv_mass, inv_inertia, accumulate_impulses)
        for j in range(n_joint):
            apply_joint_impulse(jt, j, vel, angvel, inv_mass, inv_inertia)


class Box2DLiteSolver:
    """The analytic solve of the `box2d-lite` method: `iterations` passes of sequential impulses."""

    name = "analytic"

    def __init__(self, iterations=None):
        # None: use the scene's own iteration count.
        self.iterations = iterations

    def solve(self, world):
        iterations = world.iterations if self.iterations is None else self.iterations
        mask = np.ones(world.arbiters.body1.shape[0], dtype=np.bool_)
        iterate(world.arbiters, world.joints, world.vel, world.angvel, world.inv_mass,
                world.inv_inertia, iterations, world.accumulate_impulses, mask)
        return None


class Box2DLiteMethod:
    """The `box2d-lite` method after collide: pre-step -> contact solve -> integrate velocities."""

    name = "box2d-lite"

    def __init__(self, scene):
        self._no_margin = np.zeros(len(scene.bodies))

    def default_solver(self):
        return Box2DLiteSolver()

    def contact_margins(self, world):
        # Box2D-Lite creates contacts only for touching or penetrating boxes.
        return self._no_margin

    def advance(self, world):
        world.prestep()
        stats = world.solver.solve(world)
        integrate_velocities(world.pos, world.angle, world.vel, world.angvel, world.dt)
        return stats
