"""Seeded random variants of every hard-case category of METRICS.md section 5 (issue 17).

The suite in bench/hard_cases.py is a handful of fixed scenes; a user brings other sizes and
arrangements. `variant(category, seed)` builds one scene of a category from its seed, varying
what a user would vary, and `evaluate_variant` judges it with the suite's own criteria
(bench.hard_cases.measure), so a failing seed replays exactly:

    tall stack   columns of 20-60 boxes, sizes 0.5-2 m, mixed masses, jitter up to 2 cm
    mass ratio   10:1 to 1000:1, a heavy box on a tower of light ones or a heavy plank on light boxes
    bullet       50-300 m/s at random heights and angles, into one box or into a wall of boxes
    overlap      10-50 % overlap, in a column or in a pile
    plates       2-5 cm thick, stacked flat or crossed over pairs of short plates
    pyramid      20-30 rows, box sizes, gaps and masses varied
    joint chain  10-60 links hanging from a fixed point with a load of 10 to 300 link masses

`hybrid-impulse bench stability --random N --seed S` runs seeds S .. S+N-1 of every category.
"""
import math
import random
from collections import namedtuple

from engine.catalog import body_data, joint_data, scene_data
from bench.hard_cases import CATEGORIES, SECONDS, measure, run_case
from engine.scene import scene_from_dict

Variant = namedtuple("Variant", ["category", "seed", "kind", "data"])
# data: the impulse-scene/1 mapping (no solver block); kind: which arrangement of the category.

JITTER = 0.02  # m: the most a column's box is shifted sideways


# The variants' own friction where a body has no drawn one (the ground, a chain's links).
FRICTION = 0.6


def _body(size, mass, position, friction=FRICTION, **motion):
    return body_data(size, mass, position, friction, **motion)


def _ground():
    return _body((200.0, 20.0), None, (0.0, -10.0))


def _log_uniform(rng, low, high):
    return math.exp(rng.uniform(math.log(low), math.log(high)))


def _friction(rng):
    return rng.uniform(0.4, 0.8)


# ------------------------------------------------------------------ the categories


def _tall_stack(rng):
    boxes = rng.randint(20, 60)
    uniform = rng.random() < 0.5
    size = rng.uniform(0.5, 2.0)
    bodies, y = [_ground()], 0.0
    for _ in range(boxes):
        w, h = (size, size) if uniform else (rng.uniform(0.5, 2.0), rng.uniform(0.5, 2.0))
        density = rng.uniform(0.5, 2.0)  # mixed masses: up to 4:1 per unit area
        bodies.append(_body((w, h), density * w * h, (rng.uniform(-JITTER, JITTER), y + h / 2), _friction(rng)))
        y += h
    return ("uniform" if uniform else "mixed") + f" column of {boxes}", bodies, []


def _mass_ratio(rng):
    ratio = _log_uniform(rng, 10.0, 1000.0)
    light = rng.uniform(0.5, 5.0)
    if rng.random() < 0.5:
        count = rng.randint(1, 6)
        size = rng.uniform(0.5, 1.5)
        bodies, y = [_ground()], 0.0
        for _ in range(count):
            bodies.append(_body((size, size), light, (rng.uniform(-JITTER, JITTER), y + size / 2), _friction(rng)))
            y += size
        heavy = rng.uniform(0.8, 1.5) * size
        bodies.append(_body((heavy, heavy), ratio * light, (rng.uniform(-JITTER, JITTER), y + heavy / 2),
                            _friction(rng)))
        return f"{ratio:.0f}:1 on a tower of {count}", bodies, []
    supports = rng.randint(2, 3)
    length = rng.uniform(2.0, 6.0)
    thick = rng.uniform(0.2, 0.5)
    size = rng.uniform(0.3, 1.0)
    span = length - size - 0.1
    bodies = [_ground()]
    for i in range(supports):
        x = -span / 2 + span * i / (supports - 1)
        bodies.append(_body((size, size), light, (x, size / 2), _friction(rng)))
    bodies.append(_body((length, thick), ratio * light, (rng.uniform(-0.05, 0.05), size + thick / 2), _friction(rng)))
    return f"{ratio:.0f}:1 plank on {supports}", bodies, []


def _bullet(rng):
    speed = rng.uniform(50.0, 300.0)
    size = rng.uniform(0.1, 0.3)
    mass = rng.uniform(0.05, 0.5)
    angle = math.radians(rng.uniform(-20.0, 20.0))
    distance = rng.uniform(3.0, 8.0)
    bodies = [_ground()]
    if rng.random() < 0.5:
        target = rng.uniform(0.8, 2.0)
        bodies.append(_body((target, target), rng.uniform(10.0, 50.0), (0.0, target / 2), _friction(rng)))
        face, low, high, kind = -target / 2, 0.0, target, "one box"
    else:
        rows = rng.randint(2, 6)
        cols = rng.randint(1, 3)
        brick = rng.uniform(0.5, 1.0)
        for r in range(rows):
            for c in range(cols):
                bodies.append(_body((brick, brick), rng.uniform(5.0, 20.0),
                                    (c * brick + rng.uniform(-JITTER, JITTER), (r + 0.5) * brick), _friction(rng)))
        face, low, high, kind = -brick / 2, 0.0, rows * brick, f"a wall {rows} high, {cols} thick"
    # Aim at a point on the near face, away from its ends; keep the start above the ground.
    aim_y = rng.uniform(low + 0.25 * (high - low), low + 0.75 * (high - low))
    start_y = aim_y - distance * math.sin(angle)
    if start_y < size:
        angle = -abs(angle)
        start_y = aim_y - distance * math.sin(angle)
    start_x = face - size / 2 - distance * math.cos(angle)
    velocity = (speed * math.cos(angle), speed * math.sin(angle))
    bodies.append(_body((size, size), mass, (start_x, start_y), _friction(rng), velocity=velocity))
    return f"{speed:.0f} m/s at {math.degrees(angle):+.0f} deg into {kind}", bodies, []


def _overlap(rng):
    percent = rng.uniform(10.0, 50.0)
    keep = 1.0 - percent / 100.0
    bodies = [_ground()]
    if rng.random() < 0.5:
        count = rng.randint(3, 10)
        size = rng.uniform(0.5, 1.5)
        y = size / 2 - (1.0 - keep) * size  # the bottom box overlaps the ground too
        for _ in range(count):
            bodies.append(_body((size, size), rng.uniform(0.5, 5.0) * size * size, (rng.uniform(-JITTER, JITTER), y),
                                _friction(rng)))
            y += keep * size
        return f"column of {count} at {percent:.0f} %", bodies, []
    cols = rng.randint(2, 5)
    rows = rng.randint(2, 5)
    size = rng.uniform(0.5, 1.5)
    step = keep * size
    for r in range(rows):
        for c in range(cols):
            x = (c - (cols - 1) / 2) * step + rng.uniform(-0.05, 0.05) * size
            y = size / 2 - (1.0 - keep) * size + r * step
            bodies.append(_body((size, size), rng.uniform(0.5, 5.0) * size * size, (x, y), _friction(rng),
                                rotation=rng.uniform(-0.1, 0.1)))
    return f"pile {cols} x {rows} at {percent:.0f} %", bodies, []


def _plates(rng):
    thick = rng.uniform(0.02, 0.05)
    count = rng.randint(5, 20)
    bodies = [_ground()]
    if rng.random() < 0.5:
        width = rng.uniform(1.0, 4.0)
        for i in range(count):
            w = width * rng.uniform(0.7, 1.0)
            bodies.append(_body((w, thick), rng.uniform(0.2, 2.0) * w, (rng.uniform(-JITTER, JITTER), thick * (i + 0.5)),
                                _friction(rng)))
        return f"{count} plates {100 * thick:.1f} cm stacked", bodies, []
    # Crossed: each layer is two short plates under a long one that spans them.
    length = rng.uniform(1.5, 4.0)
    short = rng.uniform(0.3, 0.6)
    layers = max(2, count // 3)
    y = 0.0
    for _ in range(layers):
        for side in (-1.0, 1.0):
            x = side * (length / 2 - short / 2) + rng.uniform(-JITTER, JITTER)
            bodies.append(_body((short, thick), rng.uniform(0.2, 2.0) * short, (x, y + thick / 2), _friction(rng)))
        y += thick
        bodies.append(_body((length, thick), rng.uniform(0.2, 2.0) * length, (rng.uniform(-JITTER, JITTER), y + thick / 2),
                            _friction(rng)))
        y += thick
    return f"{layers} crossed layers of plates {100 * thick:.1f} cm", bodies, []


def _pyramid(rng):
    rows = rng.randint(20, 30)
    size = rng.uniform(0.5, 1.5)
    gap = rng.uniform(0.05, 0.3) * size   # between the boxes of a row
    lift = rng.uniform(0.0, 1.0) * size   # rows start this far above the row below
    density = rng.uniform(1.0, 20.0)
    bodies = [_ground()]
    pitch = size + gap
    for r in range(rows):
        y = size / 2 + r * (size + lift) + 0.001
        for c in range(rows - r):
            x = (c - (rows - r - 1) / 2) * pitch + rng.uniform(-JITTER, JITTER)
            bodies.append(_body((size, size), density * size * size * rng.uniform(0.5, 2.0), (x, y), _friction(rng)))
    return f"{rows} rows of {size:.2f} m", bodies, []


def _joint_chain(rng):
    links = rng.randint(10, 60)
    length = rng.uniform(0.5, 1.5)
    width = rng.uniform(0.1, 0.3)
    link_mass = rng.uniform(0.5, 2.0)
    load = _log_uniform(rng, 10.0, 300.0)
    load_size = rng.uniform(0.5, 1.5)
    gap = 0.1 * length
    top = links * length + load_size + 5.0  # the load hangs clear of the ground
    bodies = [_ground()]
    joints = [joint_data(0, 1, (0.0, top))]
    for i in range(links):
        bodies.append(_body((width, length - gap), link_mass, (0.0, top - length * (i + 0.5))))
        if i > 0:
            joints.append(joint_data(i, i + 1, (0.0, top - length * i)))
    bottom = top - length * links
    bodies.append(_body((load_size, load_size), load * link_mass, (0.0, bottom - gap / 2 - load_size / 2)))
    joints.append(joint_data(links, links + 1, (0.0, bottom)))
    return f"{links} links, load {load:.0f}:1", bodies, joints


BUILDERS = {
    "tall stack": _tall_stack,
    "mass ratio": _mass_ratio,
    "bullet": _bullet,
    "overlap": _overlap,
    "plates": _plates,
    "pyramid": _pyramid,
    "joint chain": _joint_chain,
}
assert tuple(BUILDERS) == CATEGORIES


def variant(category, seed):
    """The variant of `category` drawn from `seed` (the same scene for the same pair, always)."""
    if category not in BUILDERS:
        raise ValueError(f"unknown category {category!r} (known: {', '.join(CATEGORIES)})")
    rng = random.Random(f"{category}/{seed}")
    kind, bodies, joints = BUILDERS[category](rng)
    name = f"{category.replace(' ', '_')}_variant_{seed}"
    return Variant(category, seed, kind, scene_data(name, bodies, joints))


def variant_scene(v, method="soft-step", options=None):
    """The variant's Scene with the given method (and its options) in the solver block."""
    data = dict(v.data)
    data["solver"] = {"method": method, **(options or {})}
    return scene_from_dict(data)


def evaluate_variant(v, method="soft-step", options=None, seconds=SECONDS, solver_factory=None):
    """(checks, measurements) of one variant with one method (and optionally a solver factory
    that builds the contact solver for its scene)."""
    scene = variant_scene(v, method, options)
    solver = solver_factory(scene) if solver_factory else None
    return measure(run_case(scene, seconds, solver=solver), v.category)
