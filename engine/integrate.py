"""Integration shared by every method: gravity into velocities, velocities into positions."""
import numba


@numba.njit(cache=True)
def integrate_forces(vel, inv_mass, dt, gx, gy, awake=None):
    """v += dt * g for every dynamic body (static bodies have inv_mass 0) that is awake."""
    for i in range(vel.shape[0]):
        if inv_mass[i] != 0.0 and (awake is None or awake[i]):
            vel[i, 0] += dt * gx
            vel[i, 1] += dt * gy


@numba.njit(cache=True)
def integrate_velocities(pos, angle, vel, angvel, dt):
    """x += dt * v, angle += dt * w (static bodies have zero velocity)."""
    for i in range(pos.shape[0]):
        pos[i, 0] += dt * vel[i, 0]
        pos[i, 1] += dt * vel[i, 1]
        angle[i] += dt * angvel[i]


@numba.njit(cache=True)
def apply_impulse(b1, b2, px, py, r1x, r1y, r2x, r2y, vel, angvel, inv_mass, inv_inertia):
    """Impulse P at a contact or anchor: -P on body 1, +P on body 2, at lever arms r1, r2."""
    vel[b1, 0] -= inv_mass[b1] * px
    vel[b1, 1] -= inv_mass[b1] * py
    angvel[b1] -= inv_inertia[b1] * (r1x * py - r1y * px)
    vel[b2, 0] += inv_mass[b2] * px
    vel[b2, 1] += inv_mass[b2] * py
    angvel[b2] += inv_inertia[b2] * (r2x * py - r2y * px)
