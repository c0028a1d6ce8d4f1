"""Contact solvers, and the seam where a learned solver replaces the analytic one.

A scene's method (engine/methods.py) owns the step after collide. It calls
`world.solver.solve(world)` where the contact solve happens; `World(scene, solver=...)` swaps
that one call and nothing else. The interfaces are engine/protocols.py: `ContactSolver` (with an
optional `reset(world)`), and a box2d-lite `WholeStepSolver` or soft-step `SubstepSolver` that
runs the whole step or substep loop with its contact solve in its own kernel call.

Kernel calls per box2d-lite step without sleeping (engine/solvers/whole_step.py composes the same
kernels in the same order as the separate calls, so the results are the same bit for bit):
  - the method's own plain or adaptive solve: one call for the whole step;
  - a WholeStepSolver (the learner's learned, hybrid, warm-start): its own call;
  - any other solver, a wrapper included: the collide phase (broad phase, collide, forces,
    pre-step) in one call, then `solve(world)`, then integrate.
With sleeping, for soft-step, or with `world.separate_calls = True`: World.collide,
World.prestep, solve, integrate as separate calls.

A solve must leave `world.arbiters.pn` / `pt` holding each contact's accumulated impulses and
`world.vel` / `angvel` changed by exactly the impulses it added on top of those already applied
(equal and opposite on the two bodies, so momentum is conserved). Arbiters it does not handle it
passes to the method's analytic kernel with a boolean `solve_mask` of the arbiters to solve; the
others keep what it applied and the analytic passes converge around them.

## box2d-lite (engine/solvers/box2d_lite.py)

`solve(world)` is called once per step, after `world.prestep()` (gravity, effective masses
`mass_n`/`mass_t`, lever arms `r1`/`r2`, `bias`, warm start applied). It replaces the
`world.iterations` passes of sequential impulses; the teacher target is `(pn, pt)` after them.
Deferred arbiters: `box2d_lite.iterate(arb, joints, world.bodies, iterations,
accumulate_impulses, solve_mask)` (joints are solved there too).

## soft-step (engine/solvers/soft_step.py)

`solve(world)` is called once per **substep** (`substeps` times a step), for the biased soft
contact solve of that substep. Before the call, the method has integrated gravity over the
substep, applied the warm start (contacts and joints) and solved the joints. After it, the method
integrates positions and runs the relax passes (unbiased, analytic, never replaced), so a wrong
prediction is damped rather than integrated.

What the solver sees for the substep:
  - `world.arbiters`: `normal`, `r1`/`r2`, `mass_n`/`mass_t`, `friction`, `pn`/`pt` (the
    accumulated impulses so far, already applied to the velocities);
  - `world.method.h` (substep length, s) and `world.method.substep` (0-based index);
  - `world.method.stage` (`soft_step.Stage`): `separation` (A, 2) current separation of each
    contact (positive: speculative, not yet touching), `bias_rate`, `mass_scale`,
    `impulse_scale` (A,) the soft coefficients of each arbiter (stiffer against static
    bodies), `params[MAX_PUSH]` (m/s) and `params[SLOP]` (m).

The teacher target is `(pn, pt)` after the analytic soft solve of the substep,
`soft_step.solve_contacts(world)`: `world.method.passes` passes (the `iterations` option, plus
`heavy_iterations` in a world with a high mass ratio) with the two-point block solve (and, when
the scene asks for adaptive iterations, `stage.adaptive`, freezing what has converged). To record
it, run a world with a solver that snapshots the state above, calls `solve_contacts(world)` and
snapshots `(pn, pt)`: the method then steps exactly as with its own solver (tested bit for bit).
Deferred arbiters: `soft_step.solve_contacts(world, solve_mask)`; its default mask is
`world.arbiter_awake`, and any mask must leave sleeping arbiters out (`& world.arbiter_awake`).

Stats dicts returned by the substeps' solves are summed key by key (numbers) into the step's
stats, so counts such as learned/deferred arbiter solves add up over the substeps.
"""
