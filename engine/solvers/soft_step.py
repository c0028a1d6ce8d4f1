"""The `soft-step` method: substeps, soft contacts and joints, warm starting, relax (docs/DESIGN.md, soft-step).

The method and its analytic solver; the kernels are the stages' (soft_stages.py), the substeps'
(soft_substeps.py) and the lanes' (soft_lanes.py), and a step without sleeping is one call
(soft_whole_step.py).
"""
import numpy as np

from engine.broadphase import CACHE_NEEDED, grown_pair_cache, new_pair_cache
from engine.carried import carried_keys, carried_value
from engine.protocols import SubstepSolver
from engine.solvers import soft_whole_step
from engine.solvers.soft_stages import (build_stage, run_substeps, solve_contacts_kernel, speculative_margins,
                                        substep_begin, substep_end)
from engine.solvers.soft_substeps import choose_substeps, soft_constants, substep_settings
from engine.solvers.soft_sweep import sweep_fast_bodies


def solve_contacts(world, solve_mask=None):
    """The analytic biased soft solve of the current substep over the arbiters in solve_mask
    (default: every awake arbiter; a sleeping one must never be solved)."""
    method = world.method
    if solve_mask is None:
        solve_mask = world.arbiter_awake
    return solve_contacts_kernel(world.arbiters, method.stage, world.bodies, method.use_bias, method.passes,
                                 method.block_solve, solve_mask)


class SoftStepSolver:
    """The analytic contact solve of one soft-step substep (biased, soft, block-solved)."""

    name = "analytic"

    def solve(self, world):
        solve_contacts(world)
        return None

    def run_substeps(self, world, relax_passes):
        """The step's substep loop with this solve, in one kernel call."""
        passes, frozen = run_substeps(*world.method.loop_args(world, relax_passes))
        return world.method.adaptive_stats(passes, frozen)


class SoftStepMethod:
    """The `soft-step` method after collide: prepare, then the substep loop."""

    name = "soft-step"

    def __init__(self, scene):
        self.options = options = scene.solver
        self.dt = scene.dt
        self.block_solve = options.block_solve
        self.use_bias = scene.position_correction
        self.max_substeps = max(options.substeps, options.max_substeps)
        self.constants = soft_constants(scene)
        self.need = 0.0  # the contact stiffness the stacks need (omega^2), fading (choose_substeps)
        self._set_substeps(options.substeps)
        self.stage = None  # this step's Stage, built after collide
        self.substep = 0   # index of the substep being solved
        self.passes = options.iterations
        # The one-call step's candidate pairs, kept between steps (engine/broadphase.py's pair cache).
        self._fat, self._pair_cache = new_pair_cache(len(scene.bodies))

    def _set_substeps(self, substeps):
        """The substep count and everything that follows from it (substep_settings: h, the soft
        coefficients)."""
        self.substeps = substeps
        self.settings = substep_settings(self.constants, substeps, self.dt)
        self.h, self.contact_soft, self.static_soft, self.joint_soft, self.params = self.settings

    def _chosen(self, need, substeps):
        """Keep choose_substeps' answer for the next step."""
        self.need = need
        if substeps != self.substeps:
            self._set_substeps(substeps)

    def default_solver(self):
        return SoftStepSolver()

    def reset(self, world):
        self.stage = None
        self.need = 0.0
        self._set_substeps(self.options.substeps)

    def contact_margins(self, world):
        """Half the speculative distance per body, plus (speed_margin) its reach in one step."""
        reach_dt = world.dt if self.options.speed_margin else 0.0
        return speculative_margins(world.vel, world.angvel, world.half, world.inv_mass,
                                   0.5 * self.options.speculative_distance, reach_dt,
                                   float(np.hypot(*world.gravity)) * world.dt)

    def pair_cache(self):
        """The pair cache array, grown first if the last step's pairs did not fit."""
        if self._pair_cache[CACHE_NEEDED]:
            self._pair_cache = grown_pair_cache(self._pair_cache)
        return self._pair_cache

    def whole_step(self, world):
        """The step without sleeping: with the method's own solve, collide and advance in one
        kernel call (engine/solvers/soft_whole_step.py, the same kernels in the same order);
        with any other solver, World.collide and advance. Returns the stats."""
        if not isinstance(world.solver, SoftStepSolver):
            world.collide()
            return self.advance(world)
        gx, gy = world.gravity.tolist()
        store, need, substeps, passes, frozen = soft_whole_step.whole_step(
            world.body_block, world.flat_arbiters(), self._fat, self.pair_cache(), world.flat_joints(), world.dt,
            gx, gy, world.warm_starting, self.constants, self.need, self.substeps)
        world.set_flat_arbiters(store)
        self._chosen(need, substeps)
        return self.adaptive_stats(passes, frozen)

    def advance(self, world):
        arb = world.arbiters
        if not world.warm_starting:
            world.joints.p[:] = 0.0
        g = float(np.hypot(*world.gravity))
        self._chosen(*choose_substeps(arb, world.joints, world.half, world.angle, world.inv_mass, world.inv_inertia, g,
                                      self.constants, self.need, self.substeps, self.dt))
        self.stage, self.passes, relax_passes = build_stage(arb, world.pos, world.angle, world.inv_mass,
                                                            world.inv_inertia, world.arbiter_awake, self.constants,
                                                            self.settings, g)
        # A SubstepSolver (the method's own) runs the whole loop in one call; any other solver is
        # called per substep.
        if isinstance(world.solver, SubstepSolver):
            stats = world.solver.run_substeps(world, relax_passes)
        else:
            stats = self._substep_loop(world, relax_passes)
        if self.options.sweep:
            sweep_fast_bodies(self.stage.pos0, self.stage.angle0, world.pos, world.angle, world.half,
                              world.inv_mass, arb.body1, arb.body2, arb.count)
        return stats

    def loop_args(self, world, relax_passes):
        """run_substeps' arguments for this step."""
        return (world.arbiters, world.joints, self.stage, *world.bodies, world.gravity[0], world.gravity[1],
                self.substeps, self.use_bias, self.passes, relax_passes, self.block_solve, _body_awake(world),
                world.arbiter_awake, world.joint_awake)

    def adaptive_stats(self, passes, frozen):
        """With adaptive iterations, a step reports its contact solves' work (every substep's
        biased and relax solves): arbiter passes, and arbiters frozen at the end of each solve,
        summed; None without (the plain method reports nothing)."""
        if not self.options.adaptive:
            return None
        return {"arbiter_passes": int(passes), "frozen": int(frozen)}

    def _substep_loop(self, world, relax_passes):
        """run_substeps stage for stage, with the contact solve left to world.solver."""
        arb, jt, stage = world.arbiters, world.joints, self.stage
        body_awake, arbiter_awake, joint_awake = _body_awake(world), world.arbiter_awake, world.joint_awake
        totals = {}
        for substep in range(self.substeps):
            self.substep = substep
            substep_begin(arb, jt, stage, world.bodies, world.gravity[0], world.gravity[1], self.use_bias,
                          self.passes, body_awake, arbiter_awake, joint_awake)
            _add_stats(totals, world.solver.solve(world))
            substep_end(arb, jt, stage, world.bodies, relax_passes, self.block_solve, arbiter_awake, joint_awake)
        return totals

    # ------------------------------------------------------------ carried state (engine/carried.py)

    def carried_state(self):
        """What the next step reads of this method: the stiffness its stacks need (fading over
        seconds) and the substeps it chose from it."""
        return {"need": np.float64(self.need), "substeps": np.int64(self.substeps)}

    def restore_carried_state(self, state):
        """Put back carried_state's values, each checked first (SnapshotError names the key)."""
        carried_keys(state, ("need", "substeps"))
        need = float(carried_value(state, "need", np.float64, (), minimum=0.0))
        substeps = int(carried_value(state, "substeps", np.int64, (), minimum=self.options.substeps,
                                     maximum=self.max_substeps))
        self.need = need
        if substeps != self.substeps:
            self._set_substeps(substeps)
        self.stage = None


def _body_awake(world):
    """Per-body mask of the bodies this step moves (every body unless the scene sleeps)."""
    if world.sleep is None:
        return np.ones(world.n_bodies, dtype=np.bool_)
    return world.sleep.awake


def _add_stats(totals, stats):
    """Sum a substep's statistics into the step's: numbers add, and so do counts in a dict
    (deferral reasons); anything else is the last substep's."""
    for key, value in (stats or {}).items():
        if isinstance(value, (int, float)) and not isinstance(value, bool) and key in totals:
            totals[key] += value
        elif isinstance(value, dict) and isinstance(totals.get(key), dict):
            _add_stats(totals[key], value)
        else:
            totals[key] = dict(value) if isinstance(value, dict) else value
