"""Integration shared by every method: gravity into velocities, velocities into positions."""
from collections import namedtuple

import numba

# A world's bodies as the kernels take them: poses (n, 2) and (n,), velocities likewise, and the
# inverse masses and inertias (zero for static bodies). World.bodies holds its own arrays this way.
Bodies = namedtuple("Bodies", ["pos", "angle", "vel", "angvel", "inv_mass", "inv_inertia"])


@numba.njit(cache=True)
def integrate_forces(bodies, dt, gx, gy, awake=None):
    """v += dt * g for every dynamic body (static bodies have inv_mass 0) that is awake."""
    for i in range(bodies.vel.shape[0]):
        if bodies.inv_mass[i] != 0.0 and (awake is None or awake[i]):
            bodies.vel[i, 0] += dt * gx
            bodies.vel[i, 1] += dt * gy


@numba.njit(cache=True)
def integrate_velocities(bodies, dt):
    """x += dt * v, angle += dt * w (static bodies have zero velocity)."""
    for i in range(bodies.pos.shape[0]):
        bodies.pos[i, 0] += dt * bodies.vel[i, 0]
        bodies.pos[i, 1] += dt * bodies.vel[i, 1]
        bodies.angle[i] += dt * bodies.angvel[i]


@numba.njit(cache=True)
def apply_impulse(bodies, b1, b2, px, py, r1x, r1y, r2x, r2y):
    """Impulse P at a contact or anchor: -P on body 1, +P on body 2, at lever arms r1, r2."""
    bodies.vel[b1, 0] -= bodies.inv_mass[b1] * px
    bodies.vel[b1, 1] -= bodies.inv_mass[b1] * py
    bodies.angvel[b1] -= bodies.inv_inertia[b1] * (r1x * py - r1y * px)
    bodies.vel[b2, 0] += bodies.inv_mass[b2] * px
    bodies.vel[b2, 1] += bodies.inv_mass[b2] * py
    bodies.angvel[b2] += bodies.inv_inertia[b2] * (r2x * py - r2y * px)
