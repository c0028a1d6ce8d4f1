"""The world: bodies as arrays, and the step, read top to bottom.

    broad phase -> collide (arbiters, warm-start matching) -> integrate forces
    -> pre-step (contacts, joints) -> contact solve (the replaceable solver)
    -> integrate velocities
"""
import numba
import numpy as np

from engine import arbiters as arbiter_store
from engine.arbiters import prestep_contacts, update_arbiters
from engine.broadphase import overlapping_pairs
from engine.joints import make_joints, prestep_joints

# Box2D-Lite's position correction: fraction of penetration removed per step, and the
# penetration allowed before it kicks in (keeps resting contacts from jittering).
BIAS_FACTOR = 0.2
ALLOWED_PENETRATION = 0.01


@numba.njit(cache=True)
def integrate_forces(vel, inv_mass, dt, gx, gy):
    for i in range(vel.shape[0]):
        if inv_mass[i] != 0.0:
            vel[i, 0] += dt * gx
            vel[i, 1] += dt * gy


@numba.njit(cache=True)
def integrate_velocities(pos, angle, vel, angvel, dt):
    for i in range(pos.shape[0]):
        pos[i, 0] += dt * vel[i, 0]
        pos[i, 1] += dt * vel[i, 1]
        angle[i] += dt * angvel[i]


def _default_solver(scene):
    from engine.methods import analytic_solver

    return analytic_solver(scene)


class World:
    """A scene in motion. `solver` replaces the contact solve; None means the scene's method."""

    def __init__(self, scene, solver=None):
        self.scene = scene
        self.solver = solver if solver is not None else _default_solver(scene)
        self.dt = scene.dt
        self.iterations = scene.iterations
        self.gravity = np.array(scene.gravity, dtype=np.float64)
        self.accumulate_impulses = scene.accumulate_impulses
        self.warm_starting = scene.warm_starting
        self.position_correction = scene.position_correction
        bodies = scene.bodies
        self.n_bodies = len(bodies)
        self.half = np.array([b.size for b in bodies], dtype=np.float64) * 0.5
        mass = np.array([np.inf if b.mass is None else b.mass for b in bodies], dtype=np.float64)
        size = np.array([b.size for b in bodies], dtype=np.float64)
        static = ~np.isfinite(mass)
        inertia = mass * (size[:, 0] ** 2 + size[:, 1] ** 2) / 12.0
        with np.errstate(divide="ignore", invalid="ignore"):
            self.inv_mass = np.where(static, 0.0, 1.0 / mass)
            self.inv_inertia = np.where(static, 0.0, 1.0 / inertia)
        self.friction = np.array([b.friction for b in bodies], dtype=np.float64)
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self):
        """Back to the scene's initial state: stepping again repeats bit for bit."""
        bodies = self.scene.bodies
        self.pos = np.array([b.position for b in bodies], dtype=np.float64)
        self.angle = np.array([b.rotation for b in bodies], dtype=np.float64)
        self.vel = np.array([b.velocity for b in bodies], dtype=np.float64)
        self.angvel = np.array([b.angular_velocity for b in bodies], dtype=np.float64)
        self.joints = make_joints(self.scene.joints, self.pos, self.angle)
        self.arbiters = arbiter_store.empty()
        self.step_count = 0
        self.last_stats = {}
        if hasattr(self.solver, "reset"):
            self.solver.reset(self)

    @property
    def time(self):
        return self.step_count * self.dt

    def state(self):
        """The current state as plain lists, shaped like a reference frame."""
        return {
            "position": self.pos.tolist(),
            "rotation": self.angle.tolist(),
            "velocity": self.vel.tolist(),
            "angular_velocity": self.angvel.tolist(),
        }

    @property
    def contact_count(self):
        return int(self.arbiters.count.sum())

    def is_finite(self):
        return bool(np.isfinite(self.pos).all() and np.isfinite(self.angle).all()
                    and np.isfinite(self.vel).all() and np.isfinite(self.angvel).all())

    # ------------------------------------------------------------------- step

    def collide(self):
        """Broad phase and narrow phase: this step's arbiters, warm-started from the last."""
        pairs = overlapping_pairs(self.pos, self.angle, self.half, self.inv_mass)
        self.arbiters = update_arbiters(pairs, self.pos, self.angle, self.half, self.friction,
                                        self.arbiters, self.warm_starting)

    def prestep(self):
        """Forces, effective masses, biases and warm starts: the state the solver sees."""
        inv_dt = 1.0 / self.dt
        integrate_forces(self.vel, self.inv_mass, self.dt, self.gravity[0], self.gravity[1])
        bias_factor = BIAS_FACTOR if self.position_correction else 0.0
        prestep_contacts(self.arbiters, self.pos, self.vel, self.angvel, self.inv_mass,
                         self.inv_inertia, inv_dt, bias_factor, ALLOWED_PENETRATION,
                         self.accumulate_impulses)
        prestep_joints(self.joints, self.pos, self.angle, self.vel, self.angvel, self.inv_mass,
                       self.inv_inertia, inv_dt, self.position_correction, self.warm_starting)

    def step(self, n=1):
        """Advance n steps; returns the solver's statistics for the last step (may be empty)."""
        for _ in range(n):
            self.collide()
            self.prestep()
            stats = self.solver.solve(self)
            integrate_velocities(self.pos, self.angle, self.vel, self.angvel, self.dt)
            self.step_count += 1
            self.last_stats = stats or {}
        return self.last_stats
