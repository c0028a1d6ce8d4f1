"""The `box2d-lite` method: collide -> pre-step -> contact solve -> integrate velocities.

Without sleeping a step runs in as few numba calls as its solver allows (which, for which
solver: docs/SOLVER-INTERFACE.md; the same kernels, bit for bit: engine/solvers/whole_step.py).
"""
import numpy as np

from engine.broadphase import CACHE_NEEDED, grown_pair_cache, new_pair_cache
from engine.integrate import integrate_velocities
from engine.protocols import WholeStepSolver
from engine.solvers import whole_step as kernels
from engine.solvers.adaptive import AdaptiveSolver
from engine.solvers.box2d_lite import Box2DLiteSolver
from engine.solvers.certified import CertifiedSolver
from engine.solvers.passes import PLAIN

# Box2D-Lite's position correction: fraction of penetration removed per step, and the
# penetration allowed before it kicks in (keeps resting contacts from jittering).
BIAS_FACTOR = 0.2
ALLOWED_PENETRATION = 0.01


class Box2DLiteMethod:
    """The `box2d-lite` method after collide: pre-step -> contact solve -> integrate velocities."""

    name = "box2d-lite"

    def __init__(self, scene):
        self._no_margin = np.zeros(len(scene.bodies))
        self._options = scene.solver
        # The one-call step's candidate pairs, kept between steps (engine/broadphase.py's pair cache).
        self._fat, self._pair_cache = new_pair_cache(len(scene.bodies))
        self._checked = None  # the solver last checked for WholeStepSolver, and the answer
        self._solver_whole = False

    def default_solver(self):
        options = self._options
        if options.certify:
            return CertifiedSolver(max_passes=options.max_iterations)
        if options.adaptive:
            return AdaptiveSolver(min_iterations=options.adaptive_min_iterations,
                                  tolerance_factor=options.adaptive_tolerance_factor,
                                  relative_tolerance=options.adaptive_relative_tolerance)
        return Box2DLiteSolver()

    def contact_margins(self, world):
        # Box2D-Lite creates contacts only for touching or penetrating boxes.
        return self._no_margin

    def step_inputs(self, world):
        """What the one-call collide phase reads, from the world: (arrays, joints, constants) in
        whole_step.StepArrays' order, World.flat_joints' store and StepConstants' order."""
        return ((world.body_block, world.flat_arbiters(), self._fat, self.pair_cache()), world.flat_joints(),
                self.step_constants(world))

    def step_constants(self, world):
        """StepConstants' values for `world`, as Python floats and bools (numba types a NumPy
        scalar argument about 1 us slower)."""
        gx, gy = world.gravity.tolist()
        return (world.dt, gx, gy, BIAS_FACTOR if world.position_correction else 0.0, ALLOWED_PENETRATION,
                world.warm_starting, world.accumulate_impulses, world.position_correction)

    def whole_step(self, world):
        """The step without sleeping (see the module docstring); returns the stats."""
        solver = world.solver
        if solver is not self._checked:
            self._checked, self._solver_whole = solver, isinstance(solver, WholeStepSolver)
        if self._solver_whole:
            return solver.whole_step(world, self)
        self.collide_phase(world)
        stats = solver.solve(world)
        integrate_velocities(world.bodies, world.dt)
        return stats

    def plain_step(self, world, iterations, plan=PLAIN):
        """The whole step with the method's own passes in one kernel call (`plan`: a solver's
        pass_plan, engine/solvers/passes.py); returns (arbiters, arbiter passes, arbiters frozen,
        passes, arbiters uncertified)."""
        store, *counts = kernels.whole_step(
            world.body_block, world.flat_arbiters(), self._fat, self.pair_cache(), world.flat_joints(),
            self.step_constants(world), iterations, plan)
        return world.set_flat_arbiters(store), *counts

    def pair_cache(self):
        """The pair cache array, grown first if the last step's pairs did not fit."""
        if self._pair_cache[CACHE_NEEDED]:
            self._pair_cache = grown_pair_cache(self._pair_cache)
        return self._pair_cache

    def collide_phase(self, world):
        """World.collide and World.prestep (no sleeping) in one kernel call; the arbiters are
        held flat. Returns their count."""
        return world.set_flat_arbiters(kernels.collide(self.step_inputs(world)))

    def advance(self, world):
        world.prestep()
        stats = world.solver.solve(world)
        integrate_velocities(world.bodies, world.dt)
        return stats
