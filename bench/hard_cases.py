"""The hard-case suite and the stability criteria of docs/METRICS.md section 5.

One implementation of the criteria, used by `hybrid-impulse bench stability` and the tests:

    finite      every position, rotation and velocity stays finite
    stack       (stacks) the top body ends at most 0.3 m below its settled height and no box
                ever moves more than 0.3 m sideways from where it started
    heavy       (mass ratios) the heavy body ends within 0.1 m of where it should rest
    no_tunnel   (bullets) the bullet never gets past the centre of the box it hits (the box
                nearest its line of flight): it never crosses the box's centre line, across
                its direction of flight, within the box's extent along that line
    separate    (overlap) no body ever exceeds 10 m/s, and no contact penetrates more than 0.02 m
                at the end
    gentle      (overlap) no body ever moves (its velocity, or its displacement over a step) faster
                than 3 m/s (Box2D v3's push-out limit) plus what gravity gave it: sqrt(2 g d)
                for a body d below the highest it has been, and one step of gravity
    thickness   (plates) no contact ever penetrates more than a quarter of the plate thickness,
                and the plates keep their order (every plate that starts a plate's thickness
                or more below another ends below it)
    chain       (joint chains) the load ends at most 0.3 m below where it started
    at_rest     every body (its centre, and its fastest point) is slower than 0.5 m/s at the end

A body's speed is the speed of its centre; the fastest point adds |w| times its half diagonal.

"Settled height" is where a body rests with every gap below it closed (a pyramid's rows start
apart; a stack whose top sinks into the box below loses height). Pure engine: no learner import.
A caller can run a case with any contact solver through `run_case(..., solver=...)`.
"""
from collections import namedtuple
from dataclasses import dataclass, field

import numpy as np

from engine.catalog import solver_scene
from engine.world import World

SECONDS = 20.0
FALL_LIMIT = 0.3          # m: a stack's top may lose this much height, a box move this far sideways
HEAVY_LIMIT = 0.1         # m: a heavy body ends this close to where it should rest
OVERLAP_SPEED_LIMIT = 10.0  # m/s
OVERLAP_END_PENETRATION = 0.02  # m
PUSH_SPEED_LIMIT = 3.0    # m/s: the most an overlap's push-out may move a body (Box2D v3's default)
PLATE_PENETRATION = 0.25  # fraction of the plate thickness
REST_SPEED = 0.5          # m/s


@dataclass(frozen=True)
class HardCase:
    name: str           # a catalog name (suffix included)
    category: str       # one of CATEGORIES
    params: dict = field(default_factory=dict)
    tag: str = ""       # tells apart cases of one catalog name

    @property
    def label(self):
        return f"{self.name}_{self.tag}" if self.tag else self.name


CATEGORIES = ("tall stack", "mass ratio", "bullet", "overlap", "plates", "pyramid", "joint chain")
CRITERIA_OF = {
    "tall stack": ("finite", "stack", "at_rest"),
    "mass ratio": ("finite", "stack", "heavy", "at_rest"),
    "bullet": ("finite", "no_tunnel", "at_rest"),
    "overlap": ("finite", "separate", "gentle", "at_rest"),
    "plates": ("finite", "stack", "thickness", "at_rest"),
    "pyramid": ("finite", "stack", "at_rest"),
    "joint chain": ("finite", "chain", "at_rest"),
}
CRITERIA = ("finite", "stack", "heavy", "no_tunnel", "separate", "gentle", "thickness", "chain", "at_rest")

# Every category of METRICS.md section 5, at both ends of its range where it has one.
SUITE = (
    HardCase("tall_stack_20", "tall stack", {"gap": 0.0}),
    HardCase("tall_stack_30", "tall stack", {"gap": 0.0}),
    HardCase("tall_stack_40", "tall stack", {"gap": 0.0}),
    HardCase("tall_stack_50", "tall stack", {"gap": 0.0}),
    # Boxes shifted by up to 5 cm: each contact carries its load unevenly, and soft contacts
    # too weak for the column's weight let it buckle (soft-step stiffens them with substeps).
    HardCase("tall_stack_30", "tall stack", {"gap": 0.0, "jitter": 0.05}, tag="jitter"),
    HardCase("heavy_on_light_100", "mass ratio"),
    HardCase("heavy_on_light_1000", "mass ratio"),
    HardCase("heavy_plank_200", "mass ratio"),
    HardCase("heavy_plank_1000", "mass ratio"),
    HardCase("bullet_50", "bullet"),
    HardCase("bullet_100", "bullet"),
    HardCase("bullet_200", "bullet"),
    HardCase("overlap_25", "overlap"),
    HardCase("plates_5", "plates"),
    HardCase("pyramid_20", "pyramid"),
    HardCase("hanging_chain_30", "joint chain"),
)

Run = namedtuple("Run", [
    "scene", "pos", "angle", "speed", "point_speed", "finite", "penetration", "energy",
])
# pos (steps + 1, n, 2), angle (steps + 1, n), speed (steps + 1, n): each body's centre,
# point_speed (steps + 1, n): its fastest point;
# penetration (steps,): deepest contact in each step; energy (steps + 1,): kinetic + potential.


def case_scene(case, method="box2d-lite", options=None):
    """The case's scene with the given method (and its options) in the solver block."""
    return solver_scene(case.name, method, options, case.params)


def _energy(world):
    mass = np.where(world.inv_mass > 0.0, 1.0 / np.where(world.inv_mass > 0.0, world.inv_mass, 1.0), 0.0)
    inertia = np.where(world.inv_inertia > 0.0, 1.0 / np.where(world.inv_inertia > 0.0, world.inv_inertia, 1.0), 0.0)
    kinetic = 0.5 * (mass * (world.vel ** 2).sum(axis=1) + inertia * world.angvel ** 2)
    potential = -mass * (world.pos @ world.gravity)
    return float(kinetic.sum() + potential.sum())


def _point_speed(world):
    radius = np.hypot(world.half[:, 0], world.half[:, 1])
    return np.hypot(world.vel[:, 0], world.vel[:, 1]) + np.abs(world.angvel) * radius


def _deepest_penetration(arb):
    if arb.body1.shape[0] == 0:
        return 0.0
    sep = np.where(np.arange(2)[None, :] < arb.count[:, None], arb.separation, np.inf)
    return max(0.0, -float(sep.min()))


def run_case(scene, seconds=SECONDS, solver=None):
    """Step the scene for `seconds` of simulated time and keep what the criteria need."""
    world = World(scene, solver=solver)
    steps = int(round(seconds / scene.dt))
    n = world.n_bodies
    pos = np.empty((steps + 1, n, 2))
    angle = np.empty((steps + 1, n))
    speed = np.empty((steps + 1, n))
    point_speed = np.empty((steps + 1, n))
    energy = np.empty(steps + 1)
    penetration = np.zeros(steps)
    pos[0], angle[0], energy[0] = world.pos, world.angle, _energy(world)
    speed[0], point_speed[0] = np.hypot(*world.vel.T), _point_speed(world)
    finite = True
    for k in range(steps):
        world.step()
        if not world.is_finite():
            finite = False
            pos, angle, energy, penetration = pos[:k + 1], angle[:k + 1], energy[:k + 1], penetration[:k]
            speed, point_speed = speed[:k + 1], point_speed[:k + 1]
            break
        pos[k + 1], angle[k + 1] = world.pos, world.angle
        speed[k + 1], point_speed[k + 1] = np.hypot(*world.vel.T), _point_speed(world)
        energy[k + 1] = _energy(world)
        penetration[k] = _deepest_penetration(world.arbiters)
    return Run(scene, pos, angle, speed, point_speed, finite, penetration, energy)


# ------------------------------------------------------------------ geometry of the cases


def settled_heights(scene):
    """Each body's centre height with every gap below it closed (axis-aligned boxes).

    Bodies are placed bottom-up: a box rests on the highest settled top among the bodies
    below it that overlap it horizontally, or on the ground.
    """
    bodies = scene.bodies
    half_w = np.array([abs(np.cos(b.rotation)) * b.size[0] + abs(np.sin(b.rotation)) * b.size[1] for b in bodies]) / 2
    half_h = np.array([abs(np.sin(b.rotation)) * b.size[0] + abs(np.cos(b.rotation)) * b.size[1] for b in bodies]) / 2
    x = np.array([b.position[0] for b in bodies])
    y = np.array([b.position[1] for b in bodies])
    settled = y.copy()
    top = y + half_h
    static = [i for i, b in enumerate(bodies) if b.mass is None]
    dynamic = sorted((i for i, b in enumerate(bodies) if b.mass is not None), key=lambda i: y[i] - half_h[i])
    placed = list(static)
    for i in dynamic:
        support = [top[j] for j in placed
                   if abs(x[j] - x[i]) < half_w[i] + half_w[j] - 1e-9 and y[j] < y[i]]
        floor = max(support) if support else y[i] - half_h[i]
        settled[i] = floor + half_h[i]
        top[i] = settled[i] + half_h[i]
        placed.append(i)
    return settled


def _dynamic(scene):
    return np.array([b.mass is not None for b in scene.bodies])


def _heaviest(scene):
    return int(np.argmax([b.mass or 0.0 for b in scene.bodies]))


def _smallest_moving(scene):
    """The bullet: the fastest body at the start."""
    return int(np.argmax([np.hypot(*b.velocity) for b in scene.bodies]))


# ------------------------------------------------------------------ the criteria


def measure(run, category, wanted=None):
    """{criterion: passed} for the category's criteria (or those in `wanted`), plus the
    table's measurements."""
    scene, dyn = run.scene, _dynamic(run.scene)
    final_pos, final_speed = run.pos[-1], run.speed[-1]
    settled = settled_heights(scene)
    top = int(np.argmax(np.where(dyn, settled, -np.inf)))
    out = {
        "max_penetration": float(run.penetration.max()) if run.penetration.size else 0.0,
        "energy_drift": _energy_drift(run),
        "height_lost": float(settled[top] - final_pos[top, 1]) if run.finite else float("inf"),
        "peak_speed": float(run.speed[1:].max()) if run.speed.shape[0] > 1 else 0.0,
        "final_speed": float(final_speed[dyn].max()) if run.finite else float("inf"),
    }
    checks = {"finite": run.finite}
    wanted = CRITERIA_OF[category] if wanted is None else wanted
    if not run.finite:
        return {c: False for c in wanted}, out
    if "stack" in wanted:
        sideways = float(np.abs(run.pos[:, dyn, 0] - run.pos[0, dyn, 0]).max())
        out["sideways"] = sideways
        checks["stack"] = out["height_lost"] < FALL_LIMIT and sideways <= FALL_LIMIT
    if "heavy" in wanted:
        heavy = _heaviest(scene)
        where = np.array([run.pos[0, heavy, 0], settled[heavy]])
        checks["heavy"] = bool(np.hypot(*(final_pos[heavy] - where)) <= HEAVY_LIMIT)
    if "no_tunnel" in wanted:
        checks["no_tunnel"] = not _tunnelled(run, dyn)
    if "separate" in wanted:
        checks["separate"] = (out["peak_speed"] <= OVERLAP_SPEED_LIMIT
                              and run.penetration[-1] <= OVERLAP_END_PENETRATION)
    if "gentle" in wanted:
        out["push_excess"] = _push_excess(run, dyn)
        checks["gentle"] = out["push_excess"] <= 0.0
    if "thickness" in wanted:
        plates = np.flatnonzero(dyn)
        thickness = min(min(scene.bodies[i].size) for i in plates)
        start, end = run.pos[0, plates, 1], final_pos[plates, 1]
        below = start[:, None] <= start[None, :] - thickness  # [i, j]: plate i starts under plate j
        order_kept = bool(np.all(end[:, None] < end[None, :], where=below))
        checks["thickness"] = bool(out["max_penetration"] <= PLATE_PENETRATION * thickness and order_kept)
    if "chain" in wanted:
        load = _heaviest(scene)
        checks["chain"] = bool(run.pos[0, load, 1] - final_pos[load, 1] < FALL_LIMIT)
        out["height_lost"] = float(run.pos[0, load, 1] - final_pos[load, 1])
    checks["at_rest"] = bool(out["final_speed"] < REST_SPEED and run.point_speed[-1][dyn].max() < REST_SPEED)
    return {c: bool(checks[c]) for c in wanted}, out


def _tunnelled(run, dyn):
    """Whether the bullet (the fastest body at the start) crossed the centre line of the box
    nearest its line of flight, within that box's extent along the line."""
    scene = run.scene
    bullet = _smallest_moving(scene)
    direction = np.array(scene.bodies[bullet].velocity) / np.hypot(*scene.bodies[bullet].velocity)
    across = np.array([-direction[1], direction[0]])
    others = [i for i in np.flatnonzero(dyn) if i != bullet]
    start = run.pos[0, others] - run.pos[0, bullet]
    lateral = np.abs(start @ across)
    lateral[start @ direction <= 0.0] = np.inf  # only boxes ahead of it
    target = others[int(np.argmin(lateral))]
    offset = run.pos[:, bullet] - run.pos[:, target]
    ahead, side = offset @ direction, offset @ across
    # The box's half extent across the line of flight, at each step's rotation.
    w, h = scene.bodies[target].size[0] / 2, scene.bodies[target].size[1] / 2
    theta = run.angle[:, target]
    reach = (np.abs(np.cos(theta) * across[0] + np.sin(theta) * across[1]) * w
             + np.abs(-np.sin(theta) * across[0] + np.cos(theta) * across[1]) * h)
    reach += max(scene.bodies[bullet].size) / 2
    if ahead[0] >= 0.0:
        return True
    for k in np.flatnonzero((ahead[:-1] < 0.0) & (ahead[1:] >= 0.0)):
        t = -ahead[k] / (ahead[k + 1] - ahead[k])
        if abs(side[k] + t * (side[k + 1] - side[k])) <= max(reach[k], reach[k + 1]):
            return True
    return False


def _push_excess(run, dyn):
    """The most any dynamic body's speed (its velocity, or its displacement over one step)
    exceeds PUSH_SPEED_LIMIT plus what gravity gave it: sqrt(2 g d) for d the drop below the
    highest it has been so far, and one step of gravity. At most 0 passes."""
    g = float(np.hypot(*run.scene.gravity))
    dt = run.scene.dt
    y = run.pos[:, dyn, 1]
    drop = np.maximum.accumulate(y, axis=0) - y
    allowed = PUSH_SPEED_LIMIT + np.sqrt(2.0 * g * drop) + g * dt
    moved = np.hypot(*np.moveaxis(np.diff(run.pos[:, dyn], axis=0), -1, 0)) / dt
    excess = max(float((run.speed[1:, dyn] - allowed[1:]).max(initial=-np.inf)),
                 float((moved - np.maximum(allowed[1:], allowed[:-1])).max(initial=-np.inf)))
    return excess


def _energy_drift(run):
    """Largest energy gain over the start, per unit weight of the dynamic bodies (metres).

    Positive means the solver added energy (a push-out lifting boxes does, a little; an
    explosion does, a lot); a dissipating scene stays at or below 0.
    """
    masses = np.array([b.mass or 0.0 for b in run.scene.bodies])
    weight = masses.sum() * float(np.hypot(*run.scene.gravity)) or 1.0
    finite = run.energy[np.isfinite(run.energy)]
    return float((finite.max() - run.energy[0]) / weight)


def evaluate_case(case, method="box2d-lite", options=None, seconds=SECONDS, solver=None):
    """(checks, measurements) of one case with one method (and optionally a solver)."""
    run = run_case(case_scene(case, method, options), seconds, solver=solver)
    return measure(run, case.category)
