"""What a user does to a world between steps: per body, a force and torque held for a run of
steps, an impulse at a point applied once, or a velocity set (docs/DESIGN.md, actions).

    actions = Actions.parse(world, [{"body": "bomb", "impulse": [0, 500], "point": [0.5, 15]},
                                    {"body": 2, "force": [30, 0], "torque": 5}])
    drive(world, actions, 60)   # the same as stepping with them over HTTP, bit for bit

Every item is checked before any is applied, so a bad one (SceneError naming it,
`actions[3].impulse`) leaves the world as it was. Applied around a run of steps: before its
first step the velocity sets and then the impulses, in the order given; before every step the
held forces and torques, as the impulse F dt (v += dt F / m, w += dt T / I), before collide.
A body an action reaches wakes with its island. The arithmetic is plain float64, in that
order, so the same actions on the same state give the same state, bit for bit.
"""
from dataclasses import dataclass

from engine.scene import SceneError, check_number, check_vector

KEYS = ("body", "force", "torque", "impulse", "point", "velocity", "angular_velocity")
EFFECTS = KEYS[1:4] + KEYS[5:]  # one of these at least (a point only places an impulse)


@dataclass(frozen=True)
class Action:
    """One item, checked: the body's index and its effects (None where not given)."""

    body: int
    force: tuple | None = None
    torque: float | None = None
    impulse: tuple | None = None
    point: tuple | None = None  # world coordinates; None: the body's centre
    velocity: tuple | None = None
    angular_velocity: float | None = None

    @property
    def held(self):
        return self.force is not None or self.torque is not None

    @property
    def once(self):
        return self.impulse is not None or self.velocity is not None or self.angular_velocity is not None


class Actions:
    """A request's actions, checked against one world (`parse`), applied around its steps."""

    def __init__(self, items=()):
        self.items = tuple(items)
        self._once = tuple(a for a in self.items if a.once)
        self._held = tuple(a for a in self.items if a.held)

    def __len__(self):
        return len(self.items)

    @classmethod
    def parse(cls, world, items, where="actions"):
        """Actions from a list of mappings (KEYS); SceneError naming the first bad field."""
        if items is None:
            return cls()
        if not isinstance(items, (list, tuple)):
            raise SceneError(where, "must be a list of actions")
        names = body_names(world)
        return cls(_action(world, names, item, f"{where}[{i}]") for i, item in enumerate(items))

    def before_step(self, world, first):
        """Apply what comes before a step: on the run's first, the velocity sets and impulses."""
        if first:
            for action in self._once:
                _apply_once(world, action)
        dt = world.dt
        for action in self._held:
            _apply_held(world, action, dt)


def drive(world, actions, steps):
    """`steps` steps of `world` with `actions` (Actions); returns the last step's stats."""
    stats = {}
    for k in range(steps):
        actions.before_step(world, k == 0)
        stats = world.step()
    return stats


def body_names(world):
    """{name: index} of the scene's named bodies."""
    return {body.name: i for i, body in enumerate(world.scene.bodies) if body.name is not None}


def _action(world, names, item, where):
    if not isinstance(item, dict):
        raise SceneError(where, "must be an object")
    for key in item:
        if key not in KEYS:
            raise SceneError(f"{where}.{key}", f"unknown key (allowed: {', '.join(KEYS)})")
    if "body" not in item:
        raise SceneError(f"{where}.body", "is required: a body index or name")
    body = _body(world, names, item["body"], f"{where}.body")
    given = {key: item[key] for key in EFFECTS + ("point",) if item.get(key) is not None}
    if "point" in given and "impulse" not in given:
        raise SceneError(f"{where}.point", "places an impulse: give `impulse` with it")
    if not any(key in given for key in EFFECTS):
        raise SceneError(where, f"gives nothing to do: give at least one of {', '.join(EFFECTS)}")
    vectors = {key: check_vector(given[key], f"{where}.{key}") for key in ("force", "impulse", "point", "velocity")
               if key in given}
    numbers = {key: check_number(given[key], f"{where}.{key}") for key in ("torque", "angular_velocity")
               if key in given}
    return Action(body, **vectors, **numbers)


def _body(world, names, value, where):
    if isinstance(value, str):
        if value not in names:
            known = ", ".join(sorted(names)) or "none: this scene's bodies have no names"
            raise SceneError(where, f"no body named {value!r} (named bodies: {known})")
        index = names[value]
    elif isinstance(value, bool) or not isinstance(value, int):
        raise SceneError(where, "must be a body index (an integer) or a body name")
    elif not 0 <= value < world.n_bodies:
        raise SceneError(where, f"must be a body index from 0 to {world.n_bodies - 1}, got {value}")
    else:
        index = value
    if world.inv_mass[index] == 0.0:
        raise SceneError(where, f"body {index} is static: actions move dynamic bodies only")
    return index


def _apply_once(world, action):
    b = action.body
    world.wake(b)
    if action.velocity is not None:
        world.vel[b, 0], world.vel[b, 1] = action.velocity
    if action.angular_velocity is not None:
        world.angvel[b] = action.angular_velocity
    if action.impulse is not None:
        px, py = action.impulse
        im, ii = float(world.inv_mass[b]), float(world.inv_inertia[b])
        world.vel[b, 0] += im * px
        world.vel[b, 1] += im * py
        if action.point is not None:
            rx = action.point[0] - float(world.pos[b, 0])
            ry = action.point[1] - float(world.pos[b, 1])
            world.angvel[b] += ii * (rx * py - ry * px)


def _apply_held(world, action, dt):
    b = action.body
    world.wake(b)
    if action.force is not None:
        im = float(world.inv_mass[b])
        world.vel[b, 0] += dt * (im * action.force[0])
        world.vel[b, 1] += dt * (im * action.force[1])
    if action.torque is not None:
        world.angvel[b] += dt * (float(world.inv_inertia[b]) * action.torque)
