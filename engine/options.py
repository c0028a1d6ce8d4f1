"""Each method's options, typed: what a scene's "solver" block may set, with defaults and bounds.

A field's metadata holds the bounds engine/scene.py validates a given value against, and
`requires`: the switch without which the option would silently do nothing.
"""
import math
from dataclasses import dataclass, field, fields
from typing import ClassVar

MAX_ITERATIONS = 10_000


def option(default, requires=None, **bounds):
    """A dataclass field whose metadata carries its bounds (and the switch it requires)."""
    return field(default=default, metadata={"requires": requires, **bounds})


@dataclass(frozen=True)
class WorkOptions:
    """Work-saving options every method honours, all off by default: adaptive iterations
    (engine/solvers/adaptive.py) and sleeping islands (engine/islands.py)."""

    method: ClassVar[str]

    # One pass for all, then an arbiter freezes once a pass changes its impulses by less than a
    # tenth of a step of gravity on its effective mass (10 x METRICS.md's absolute part, none of
    # its relative part, which would let a stack's heavily loaded arbiters freeze early).
    adaptive: bool = False
    adaptive_min_iterations: int = option(1, "adaptive", minimum=1, maximum=MAX_ITERATIONS)
    adaptive_tolerance_factor: float = option(10.0, "adaptive", minimum=0.0, maximum=1e6)
    adaptive_relative_tolerance: float = option(0.0, "adaptive", minimum=0.0, maximum=1e6)
    # Box2D's defaults: under 5 cm/s and 2 degrees/s for half a second (v3's linear threshold;
    # v2's 1 cm/s is rarely reached by Box2D-Lite's jittery stacks).
    sleep: bool = False
    sleep_linear_speed: float = option(0.05, "sleep", minimum=0.0, maximum=1e6)  # m/s
    sleep_angular_speed: float = option(math.radians(2.0), "sleep", minimum=0.0, maximum=1e6)  # rad/s
    sleep_time: float = option(0.5, "sleep", positive=True, maximum=1e6)  # s at rest before sleeping

    def to_dict(self):
        """The solver block: the method and every option that differs from its default."""
        default = type(self)()
        return {"method": self.method, **{f.name: getattr(self, f.name) for f in fields(self)
                                          if getattr(self, f.name) != getattr(default, f.name)}}


@dataclass(frozen=True)
class Box2DLiteOptions(WorkOptions):
    """`box2d-lite`: the original's step, and its certified solve."""

    method: ClassVar[str] = "box2d-lite"

    # Passes until every awake arbiter meets the certificate (engine/solvers/certified.py), at
    # most max_iterations a step, instead of the scene's fixed `iterations`.
    certify: bool = False
    max_iterations: int = option(1000, "certify", minimum=1, maximum=MAX_ITERATIONS)


@dataclass(frozen=True)
class SoftStepOptions(WorkOptions):
    """`soft-step` (engine/solvers/soft_step.py): Box2D v3's defaults where they hold the hard
    cases, stiffer where they do not (`hybrid-impulse bench stability` measures them)."""

    method: ClassVar[str] = "soft-step"

    # Box2D v3's 4 at least, up to max_substeps in a step whose stacks need stiffer contacts
    # than 4 give (tall columns, heavy boxes on light towers, thin plates).
    substeps: int = option(4, minimum=1, maximum=64)
    max_substeps: int = option(64, minimum=1, maximum=64)
    iterations: int = option(1, minimum=1, maximum=100)  # biased passes per substep (Box2D v3: 1)
    # A soft contact sags under a load F by F / (m_eff omega^2): contacts as stiff as the
    # substeps allow, joints twice that, a 1 mm slop and a second relax pass keep tall stacks,
    # chains under heavy loads and the 20-row pyramid standing.
    relax_iterations: int = option(2, minimum=0, maximum=100)  # unbiased passes per substep
    contact_hertz: float | None = option(None, minimum=0.0, maximum=1000.0)  # None: a quarter of the substep rate
    contact_damping_ratio: float = option(10.0, minimum=0.0, maximum=1000.0)
    joint_hertz: float | None = option(None, minimum=0.0, maximum=1000.0)  # None: twice the contacts'
    joint_damping_ratio: float = option(10.0, minimum=0.0, maximum=1000.0)
    max_push_speed: float = option(3.0, positive=True, maximum=1000.0)  # m/s: overlaps separate no faster
    linear_slop: float = option(0.001, minimum=0.0, maximum=1.0)  # m of penetration left alone
    speculative_distance: float = option(0.02, minimum=0.0, maximum=10.0)  # m: contacts exist this far out
    speed_margin: bool = True  # widen the speculative margin by each body's reach in a step
    block_solve: bool = True  # an arbiter's two points solved together (a 2x2 mixed LCP)
    # Mass ratios this high across a contact or joint get the heavy passes, where Gauss-Seidel
    # converges slowest.
    heavy_mass_ratio: float = option(10.0, minimum=1.0)
    heavy_iterations: int = option(2, minimum=0, maximum=100)
    heavy_relax_iterations: int = option(4, minimum=0, maximum=100)
    # While a push-out is at its cap, the passes added per substep: one more relax keeps piles
    # of overlapping boxes from toppling.
    recovery_iterations: int = option(0, minimum=0, maximum=100)
    recovery_relax_iterations: int = option(1, minimum=0, maximum=100)
    sweep: bool = True  # fast bodies swept against the bodies they had no contact with


METHOD_OPTIONS = {cls.method: cls for cls in (Box2DLiteOptions, SoftStepOptions)}
WORK_FIELDS = frozenset(f.name for f in fields(WorkOptions))
