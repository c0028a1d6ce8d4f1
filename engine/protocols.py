"""The interfaces between the world, its method and its contact solver (docs/DESIGN.md, the step)."""
from typing import Protocol, runtime_checkable


class ContactSolver(Protocol):
    """The contact solve (docs/SOLVER-INTERFACE.md says what it sees and must leave)."""

    name: str

    def solve(self, world):
        """Solve this step's (or substep's) contacts in place; returns a stats dict or None."""


@runtime_checkable
class WholeStepSolver(Protocol):
    """A box2d-lite solver that also runs the whole step without sleeping in its own kernel call."""

    def whole_step(self, world, method):
        """Collide phase (method.step_inputs(world)), solve and integrate; the step's arbiters
        held flat on the world (world.set_flat_arbiters). Returns the stats dict or None."""


@runtime_checkable
class SubstepSolver(Protocol):
    """A soft-step solver that runs the method's whole substep loop with its contact solve."""

    def run_substeps(self, world, relax_passes):
        """The step's substeps (the method's Stage prepared); returns the stats dict or None."""


class Method(Protocol):
    name: str

    def default_solver(self):
        """The method's analytic ContactSolver (with the scene's work-saving options)."""

    def contact_margins(self, world):
        """(bodies,) how far ahead each body's contacts are created (zeros: touching only)."""

    def advance(self, world):
        """The step after World.collide; returns the solver's stats dict or None."""


@runtime_checkable
class WholeStepMethod(Protocol):
    """A method that runs a step without sleeping in as few kernel calls as its solver allows."""

    def whole_step(self, world):
        """The whole step (collide included); returns the stats dict or None."""
