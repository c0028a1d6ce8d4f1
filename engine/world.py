"""The world: bodies as arrays, and the step, read top to bottom.

    broad phase -> collide (arbiters, warm-start matching) -> the scene's method advances:
      box2d-lite: integrate forces -> pre-step (contacts, joints) -> contact solve
                  (the replaceable solver) -> integrate velocities
      soft-step:  per substep: integrate forces -> warm start -> soft solve (the replaceable
                  solver) -> integrate velocities -> relax   (engine/solvers/soft_step.py)
    -> sleeping islands (when the scene sleeps)

Without sleeping, a method that is a `WholeStepMethod` (box2d-lite) runs the whole step in as
few numba calls as its solver allows (engine/solvers/box2d_lite_method.py: the same kernels,
bit for bit), and the step's arbiters come back flat: `world.arbiters` builds the namedtuple of
views on first use.

Solvers see `arbiter_awake` and `joint_awake`, per-arbiter and per-joint masks of what this
step solves: all True unless the scene's "solver" block has "sleep": true, and a sleeping
arbiter must be left alone (its impulses are kept for when its island wakes).
"""
import numpy as np

from engine import arbiters as arbiter_store
from engine.arbiters import WIDTH, update_arbiters
from engine.body_block import all_finite, new_block
from engine.broadphase import overlapping_pairs, rotations
from engine.integrate import Bodies, integrate_velocities  # noqa: F401 (re-exported)
from engine.islands import Sleep
from engine.joints import JOINT_LAYOUT, make_joints
from engine.methods import method_for
from engine.protocols import WholeStepMethod
from engine.scene import SceneError, box_inertia, check_number, check_vector
from engine.solvers.box2d_lite_method import ALLOWED_PENETRATION, BIAS_FACTOR
from engine.solvers.whole_step import prestep_phase


def _body_field(name):
    """A per-body array of World: a view on its body block; assigning to it writes into the
    block (the one-call step reads the block), with NumPy's broadcasting rules."""

    def get(world):
        return world._body_views[name]

    def put(world, value):
        world._body_views[name][...] = value

    return property(get, put)


class World:
    """A scene in motion.

    The scene's method (`scene.solver.method`) owns everything after collide; `solver`
    replaces only its contact solve (see docs/SOLVER-INTERFACE.md), None meaning the method's
    own analytic solve.
    """

    pos, angle, vel, angvel = (_body_field(name) for name in ("pos", "angle", "vel", "angvel"))
    half, inv_mass, inv_inertia, friction = (_body_field(name) for name in ("half", "inv_mass", "inv_inertia",
                                                                            "friction"))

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
        n = self.n_bodies = len(bodies)
        # Every per-body array is a view on one block, which the one-call step takes whole.
        self.body_block, self._body_views = new_block(n)
        size = np.array([b.size for b in bodies], dtype=np.float64)
        self.half = size * 0.5
        mass = np.array([np.inf if b.mass is None else b.mass for b in bodies], dtype=np.float64)
        static = ~np.isfinite(mass)
        with np.errstate(divide="ignore", invalid="ignore"):
            self.inv_mass = np.where(static, 0.0, 1.0 / mass)
            self.inv_inertia = np.where(static, 0.0, 1.0 / box_inertia(mass, size[:, 0], size[:, 1]))
        self.friction = [b.friction for b in bodies]
        self.sleep = Sleep(scene.solver, ~static) if scene.solver.sleep else None
        # A method may collide and advance in as few kernel calls as its solver allows.
        self._whole_step = self.method.whole_step if isinstance(self.method, WholeStepMethod) else None
        # True: always the separate calls (collide, then advance), which the one-call paths are
        # tested against bit for bit.
        self.separate_calls = False
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self):
        """Back to the scene's initial state: stepping again repeats bit for bit."""
        bodies = self.scene.bodies
        self.pos = [b.position for b in bodies]
        self.angle = [b.rotation for b in bodies]
        self.vel = [b.velocity for b in bodies]
        self.angvel = [b.angular_velocity for b in bodies]
        # The same arrays as the kernels take them (engine/integrate.Bodies).
        self.bodies = Bodies(self.pos, self.angle, self.vel, self.angvel, self.inv_mass, self.inv_inertia)
        self.joints = make_joints(self.scene.joints, self.pos, self.angle)
        self.arbiters = arbiter_store.empty()
        self.arbiter_awake = np.ones(0, dtype=np.bool_)
        self.joint_awake = np.ones(self.joints.body1.shape[0], dtype=np.bool_)
        if self.sleep is not None:
            self.sleep.reset()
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
    def arbiters(self):
        """This step's arbiters (engine/arbiters.py). After a one-call step they are held flat
        and the namedtuple of views is built here on first use (writes reach the flat store)."""
        if self._arbiters is None:
            self._arbiters = arbiter_store.LAYOUT.views(self._flat)
        return self._arbiters

    @arbiters.setter
    def arbiters(self, value):
        self._arbiters = value
        self._flat = None

    @property
    def joints(self):
        """The joints (engine/joints.Joints): views on the flat pair the one-call step takes."""
        return self._joints

    @joints.setter
    def joints(self, value):
        # A copy into flat storage, viewed as a Joints, so both sides read the same numbers.
        self._joint_flat = JOINT_LAYOUT.to_flat(value)
        self._joints = JOINT_LAYOUT.views(self._joint_flat)

    def flat_joints(self):
        """The joints as the one-call step takes them: one flat store (engine/joints.py)."""
        return self._joint_flat

    def flat_arbiters(self):
        """The arbiters as the one-call step takes them: one flat store (engine/arbiters.py)."""
        if self._flat is None:
            # Set from outside or made by the separate calls: a flat copy, which is the store
            # from now on (its views are built again on use).
            self._flat = arbiter_store.LAYOUT.to_flat(self._arbiters)
            self._arbiters = None
        return self._flat

    def set_flat_arbiters(self, store, views=None):
        """Hold a step's arbiters as one flat store, all awake (sleeping sets its own masks after);
        `views`, if the caller has them, saves building the namedtuple again on use. Returns their
        count."""
        self._flat = store
        self._arbiters = views
        # All awake: the mask is made when something reads it (most steps, nothing does).
        self._arbiter_awake = None
        return store.shape[0] // WIDTH

    @property
    def arbiter_awake(self):
        """Per arbiter, whether this step solves it (all True unless the scene sleeps)."""
        if self._arbiter_awake is None:
            # np.ones costs twice this in its Python wrapper.
            self._arbiter_awake = np.empty(self.arbiter_count, dtype=np.bool_)
            self._arbiter_awake.fill(True)
        return self._arbiter_awake

    @arbiter_awake.setter
    def arbiter_awake(self, mask):
        self._arbiter_awake = mask

    @property
    def contact_count(self):
        if self._arbiters is None:
            return arbiter_store.flat_contact_count(self._flat)
        return int(self._arbiters.count.sum())

    @property
    def arbiter_count(self):
        if self._arbiters is None:
            return self._flat.shape[0] // WIDTH
        return self._arbiters.body1.shape[0]

    def wake(self, body):
        """Wake `body` and its island (a no-op for an awake or static body)."""
        body = self._body_index(body)
        if self.sleep is not None:
            self.sleep.wake_body(body)

    def set_body(self, body, position=None, rotation=None, velocity=None, angular_velocity=None):
        """Change a body's state; every value is checked before any is set, and the body's
        island wakes. Raises SceneError naming the bad field."""
        body = self._body_index(body)
        given = {"position": (position, check_vector, self.pos), "rotation": (rotation, check_number, self.angle),
                 "velocity": (velocity, check_vector, self.vel),
                 "angular_velocity": (angular_velocity, check_number, self.angvel)}
        new = [(check(value, name), array) for name, (value, check, array) in given.items() if value is not None]
        if self.inv_mass[body] == 0.0 and new:
            raise SceneError("body", f"body {body} is static")
        self.wake(body)
        for value, array in new:
            array[body] = value

    def _body_index(self, body):
        if isinstance(body, bool) or not isinstance(body, (int, np.integer)) or not 0 <= body < self.n_bodies:
            raise SceneError("body", f"must be a body index from 0 to {self.n_bodies - 1}, got {body!r}")
        return int(body)

    def solve_state(self):
        """Copies of what a contact solve changes (velocities, accumulated impulses), to put
        back with set_solve_state: a solve tried and undone (teacher forcing)."""
        arb = self.arbiters
        return (self.vel.copy(), self.angvel.copy(), arb.pn.copy(), arb.pt.copy(), self.joints.p.copy())

    def set_solve_state(self, state):
        vel, angvel, pn, pt, joint_p = state
        arb = self.arbiters
        self.vel[:] = vel
        self.angvel[:] = angvel
        arb.pn[:] = pn
        arb.pt[:] = pt
        self.joints.p[:] = joint_p

    def is_finite(self):
        # The whole body block in one call: its other fields (sizes, inverse masses, friction) are
        # finite by the scene's checks, so this is the poses' and velocities' finiteness.
        return all_finite(self.body_block)

    # ------------------------------------------------------------------- step

    def collide(self):
        """Broad phase and narrow phase: this step's arbiters, warm-started from the last.

        The method says how far ahead contacts are created (per-body margins, zeros for
        box2d-lite, whose contacts are touching or penetrating only). With sleeping, pairs of
        resting bodies keep their arbiters and touched islands wake.
        """
        margin = self.method.contact_margins(self)
        cos, sin = rotations(self.angle)
        pairs = overlapping_pairs(self.pos, cos, sin, self.half, self.inv_mass, margin)
        awake = None if self.sleep is None else self.sleep.awake
        store, views = update_arbiters(pairs, self.pos, cos, sin, self.half, self.friction, margin,
                                       self.flat_arbiters(), self.warm_starting, awake)
        self.set_flat_arbiters(store, views)
        if self.sleep is None:
            return
        self.sleep.wake_touched(self.arbiters)
        self.arbiter_awake = self.sleep.arbiter_mask(self.arbiters)
        self.joint_awake = self.sleep.joint_mask(self.joints)

    def prestep(self):
        """box2d-lite's pre-step: forces, effective masses, biases and warm starts.

        This is the state the box2d-lite contact solve sees (teacher forcing records it).
        """
        awake = None if self.sleep is None else self.sleep.awake
        prestep_phase(self.arbiters, self.joints, self.bodies, self.dt, *self.gravity.tolist(),
                      BIAS_FACTOR if self.position_correction else 0.0, ALLOWED_PENETRATION,
                      self.accumulate_impulses, self.position_correction, self.warm_starting, awake,
                      None if awake is None else self.arbiter_awake, None if awake is None else self.joint_awake)

    def step(self, n=1):
        """Advance n steps; returns the solver's statistics for the last step (may be empty)."""
        if self.sleep is None and not self.separate_calls and self._whole_step is not None:
            one_call = self._whole_step
            for _ in range(n):
                self.last_stats = one_call(self) or {}
                self.step_count += 1
            return self.last_stats
        for _ in range(n):
            if self.sleep is not None:
                self.sleep.wake_disturbed(self)
                if not self.sleep.any_awake:
                    # Everything sleeps: nothing can move until something wakes it.
                    self.arbiter_awake[:] = False
                    self.joint_awake[:] = False
                    self.step_count += 1
                    self.last_stats = self._sleep_stats({})
                    continue
            self.collide()
            stats = self.method.advance(self)
            if self.sleep is not None:
                self.sleep.after_step(self)
                stats = self._sleep_stats(stats or {})
            self.step_count += 1
            self.last_stats = stats or {}
        return self.last_stats

    def _sleep_stats(self, stats):
        n_arb = self.arbiters.body1.shape[0]
        asleep = n_arb - int(np.count_nonzero(self.arbiter_awake))
        out = {"arbiters": n_arb, "asleep": asleep, "iterated": n_arb - asleep}
        out.update(stats)
        out["sleeping_bodies"] = self.sleep.sleeping_bodies
        return out
