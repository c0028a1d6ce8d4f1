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
