"""The world: bodies as arrays, and the step, read top to bottom.

    broad phase -> collide (arbiters, warm-start matching) -> the scene's method advances:
      box2d-lite: integrate forces -> pre-step (contacts, joints) -> contact solve
                  (the replaceable solver) -> integrate velocities
      soft-step:  per substep: integrate forces -> warm start -> soft solve (the replaceable
                  solver) -> integrate velocities -> relax   (engine/solvers/soft_step.py)
"""
import numpy as np

from engine import arbiters as arbiter_store
from engine.arbiters import prestep_contacts, update_arbiters
from engine.broadphase import overlapping_pairs
from engine.integrate import integrate_forces, integrate_velocities  # noqa: F401 (re-exported)
from engine.joints import make_joints, prestep_joints
from engine.methods import method_for

# Box2D-Lite's position correction: fraction of penetration removed per step, and the
# penetration allowed before it kicks in (keeps resting contacts from jittering).
BIAS_FACTOR = 0.2
ALLOWED_PENETRATION = 0.01


class World:
    """A scene in motion.

    The scene's method (`scene.solver["method"]`) owns everything after collide; `solver`
    replaces only its contact solve (see engine/solvers/__init__.py), None meaning the method's
    own analytic solve.
    """

    def __init__(self, scene, solver=None):
        self.scene = scene
        self.method = method_for(scene)
        self.solver = solver if solver is not None else self.method.default_solver()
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
        if hasattr(self.method, "reset"):
            self.method.reset(self)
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
        """Broad phase and narrow phase: this step's arbiters, warm-started from the last.

        The method says how far ahead contacts are created (per-body margins, zeros for
        box2d-lite, whose contacts are touching or penetrating only).
        """
        margin = self.method.contact_margins(self)
        pairs = overlapping_pairs(self.pos, self.angle, self.half, self.inv_mass, margin)
        self.arbiters = update_arbiters(pairs, self.pos, self.angle, self.half, self.friction,
                                        margin, self.arbiters, self.warm_starting)

    def prestep(self):
        """box2d-lite's pre-step: forces, effective masses, biases and warm starts.

        This is the state the box2d-lite contact solve sees (teacher forcing records it).
        """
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
            stats = self.method.advance(self)
            self.step_count += 1
            self.last_stats = stats or {}
        return self.last_stats
