"""Scenes in the `impulse-scene/1` format: load, validate, save.

Validation names the offending field (`bodies[3].mass`) so that a user, or the HTTP
service passing the message on, can tell exactly what to fix.
"""
import gzip
import json
import math
import re
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from engine.options import MAX_ITERATIONS, METHOD_OPTIONS, Box2DLiteOptions, WorkOptions

FORMAT = "impulse-scene/1"

# Top-level keys; `source`, `description`, `steps` and `frames` are carried by recordings.
TOP_KEYS = {
    "format", "name", "source", "description", "dt", "iterations", "gravity",
    "accumulate_impulses", "warm_starting", "position_correction", "bodies", "joints",
    "solver", "steps", "frames",
}
BODY_KEYS = {"size", "mass", "friction", "position", "rotation", "velocity", "angular_velocity", "name"}
# A body's optional name, by which actions may address it (engine/actions.py): a word, not a number.
BODY_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]{0,63}$")
JOINT_KEYS = {"body1", "body2", "anchor", "softness", "bias_factor"}


# Guards against scenes no engine step could handle in reasonable time or memory.
MAX_BODIES = 20_000
# The shortest time step, a microsecond: rates built from 1 / dt (soft-step's stiffness, squared;
# the hybrid's steps per second) overflow, or raise, for steps far shorter.
MIN_DT = 1e-6


class SceneError(ValueError):
    """A scene field is missing or invalid; `field` is its path, e.g. `bodies[2].size`."""

    def __init__(self, field_path, message):
        super().__init__(f"{field_path}: {message}")
        self.field = field_path
        self.message = message


class _Spec:
    def to_dict(self):
        """The impulse-scene/1 mapping, every field in order (vectors as lists)."""
        return {key: list(value) if isinstance(value, tuple) else value for key, value in asdict(self).items()}


@dataclass(frozen=True)
class BodySpec(_Spec):
    size: tuple
    mass: float | None  # None: static
    friction: float = 0.2
    position: tuple = (0.0, 0.0)
    rotation: float = 0.0
    velocity: tuple = (0.0, 0.0)
    angular_velocity: float = 0.0
    name: str | None = None  # how actions may address it; None: by index only

    def to_dict(self):
        out = super().to_dict()
        if out["name"] is None:
            del out["name"]  # unnamed bodies read as they always did
        return out


@dataclass(frozen=True)
class JointSpec(_Spec):
    body1: int
    body2: int
    anchor: tuple
    softness: float = 0.0
    bias_factor: float = 0.2


@dataclass(frozen=True)
class Scene:
    name: str
    bodies: tuple
    joints: tuple = ()
    dt: float = 1.0 / 60.0
    iterations: int = 10
    gravity: tuple = (0.0, -10.0)
    accumulate_impulses: bool = True
    warm_starting: bool = True
    position_correction: bool = True
    solver: WorkOptions = field(default_factory=Box2DLiteOptions)  # the method's typed options

    def __post_init__(self):
        # A solver block given as a mapping is validated into its method's typed options.
        if isinstance(self.solver, dict):
            object.__setattr__(self, "solver", _solver_block(self.solver))

    @property
    def method(self):
        return self.solver.method

    def to_dict(self):
        out = {
            "format": FORMAT, "name": self.name, "dt": self.dt, "iterations": self.iterations,
            "gravity": list(self.gravity), "accumulate_impulses": self.accumulate_impulses,
            "warm_starting": self.warm_starting, "position_correction": self.position_correction,
            "bodies": [b.to_dict() for b in self.bodies],
            "joints": [j.to_dict() for j in self.joints],
        }
        if self.solver != Box2DLiteOptions():
            out["solver"] = self.solver.to_dict()
        return out


# ------------------------------------ field checkers (check_*: other modules validate alike)


def check_number(value, where, *, positive=False, minimum=None, maximum=None):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SceneError(where, f"must be a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise SceneError(where, "must be finite")
    if positive and value <= 0.0:
        raise SceneError(where, "must be positive")
    if minimum is not None and value < minimum:
        raise SceneError(where, f"must be at least {minimum}")
    if maximum is not None and value > maximum:
        raise SceneError(where, f"must be at most {maximum}")
    return value


def _integer(value, where, *, minimum=None, maximum=None):
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise SceneError(where, "must be an integer")
    if minimum is not None and value < minimum:
        raise SceneError(where, f"must be at least {minimum}")
    if maximum is not None and value > maximum:
        raise SceneError(where, f"must be at most {maximum}")
    return value


def check_vector(value, where, *, positive=False):
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise SceneError(where, "must be a list of two numbers")
    return tuple(check_number(v, f"{where}[{i}]", positive=positive) for i, v in enumerate(value))


def _boolean(value, where):
    if not isinstance(value, bool):
        raise SceneError(where, "must be true or false")
    return value


def _mapping(value, where, allowed):
    if not isinstance(value, dict):
        raise SceneError(where, "must be an object")
    for key in value:
        if key not in allowed:
            prefix = f"{where}." if where else ""
            raise SceneError(f"{prefix}{key}", f"unknown key (allowed: {', '.join(sorted(allowed))})")
    return value


def _body(data, where):
    _mapping(data, where, BODY_KEYS)
    if "size" not in data:
        raise SceneError(f"{where}.size", "is required")
    mass = data.get("mass")
    if mass is not None:
        mass = check_number(mass, f"{where}.mass", positive=True)
    size = check_vector(data["size"], f"{where}.size", positive=True)
    if mass is not None:
        _check_invertible(mass, size, where)
    return BodySpec(
        size=size,
        mass=mass,
        friction=check_number(data.get("friction", 0.2), f"{where}.friction", minimum=0.0),
        position=check_vector(data.get("position", [0, 0]), f"{where}.position"),
        rotation=check_number(data.get("rotation", 0.0), f"{where}.rotation"),
        velocity=check_vector(data.get("velocity", [0, 0]), f"{where}.velocity"),
        angular_velocity=check_number(data.get("angular_velocity", 0.0), f"{where}.angular_velocity"),
        name=_body_name(data.get("name"), f"{where}.name"),
    )


def _body_name(value, where):
    if value is None:
        return None
    if not isinstance(value, str) or not BODY_NAME.match(value):
        raise SceneError(where, "must be a word of letters, digits, _ or - (at most 64, not starting with a digit)")
    return value


def box_inertia(mass, width, height):
    """A box's moment of inertia about its centre (scalars or arrays): World's and the check's."""
    return mass * (width * width + height * height) / 12.0


def _check_invertible(mass, size, where):
    """A dynamic body's inverse mass and inverse inertia, as the world computes them, must be
    positive and finite: one that overflows or underflows would make the body static in part
    (zero) or blow up its first contact (infinite), and some kernels divide by them."""
    if not 0.0 < 1.0 / mass < math.inf:
        raise SceneError(f"{where}.mass", "is too small to invert within the float range")
    squares = size[0] * size[0] + size[1] * size[1]
    inertia = box_inertia(mass, size[0], size[1])
    if 0.0 < inertia < math.inf and 0.0 < 1.0 / inertia < math.inf:
        return
    # Name whichever of the two is farther from 1, the likelier to be the mistake.
    if 0.0 < squares < math.inf:
        key = "mass" if abs(math.log(mass)) >= abs(math.log(squares)) else "size"
    else:
        key = "size"  # its squares alone are out of range
    raise SceneError(f"{where}.{key}", "gives a moment of inertia, mass x (width^2 + height^2) / 12, outside "
                                        "the range a float can invert; choose a mass and size nearer 1")


def _joint(data, where, n_bodies, bodies):
    _mapping(data, where, JOINT_KEYS)
    for key in ("body1", "body2", "anchor"):
        if key not in data:
            raise SceneError(f"{where}.{key}", "is required")
    b1 = _integer(data["body1"], f"{where}.body1", minimum=0, maximum=n_bodies - 1)
    b2 = _integer(data["body2"], f"{where}.body2", minimum=0, maximum=n_bodies - 1)
    if b1 == b2:
        raise SceneError(f"{where}.body2", "must differ from body1")
    if bodies[b1].mass is None and bodies[b2].mass is None:
        raise SceneError(where, "joins two static bodies")
    return JointSpec(
        body1=b1, body2=b2,
        anchor=check_vector(data["anchor"], f"{where}.anchor"),
        softness=check_number(data.get("softness", 0.0), f"{where}.softness", minimum=0.0),
        bias_factor=check_number(data.get("bias_factor", 0.2), f"{where}.bias_factor", minimum=0.0, maximum=1.0),
    )


def _option_value(spec, value, where):
    """A given option value, checked by its field's type and bounds."""
    bounds = {k: v for k, v in spec.metadata.items() if k != "requires"}
    if spec.type is bool:
        return _boolean(value, where)
    if spec.type is int:
        return _integer(value, where, **bounds)
    if value is None and spec.default is None:
        return None  # null: the method's own choice
    return check_number(value, where, **bounds)


def _solver_block(data):
    if not isinstance(data, dict):
        raise SceneError("solver", "must be an object")
    method = data.get("method", "box2d-lite")
    if method not in METHOD_OPTIONS:
        raise SceneError("solver.method", f"unknown method {method!r} (known: {', '.join(METHOD_OPTIONS)})")
    options = METHOD_OPTIONS[method]
    specs = {spec.name: spec for spec in fields(options)}
    _mapping(data, "solver", {"method", *specs})
    given = {key: _option_value(specs[key], value, f"solver.{key}") for key, value in data.items() if key != "method"}
    for key in given:
        switch = specs[key].metadata.get("requires")
        if switch and given.get(switch) is not True:
            raise SceneError(f"solver.{key}", f"applies only with solver.{switch}: true")
    if given.get("certify") and given.get("adaptive"):
        raise SceneError("solver.certify", "does not combine with solver.adaptive (both decide when passes stop)")
    return options(**given)


def scene_from_dict(data):
    """Validate a scene mapping and build a Scene; raises SceneError naming the bad field."""
    _mapping(data, "", TOP_KEYS)
    fmt = data.get("format", FORMAT)
    if fmt != FORMAT:
        raise SceneError("format", f"must be {FORMAT!r}")
    name = data.get("name", "scene")
    if not isinstance(name, str) or not name or len(name) > 200:
        raise SceneError("name", "must be a non-empty string of at most 200 characters")
    bodies = data.get("bodies")
    if not isinstance(bodies, list) or not bodies:
        raise SceneError("bodies", "must be a non-empty list")
    if len(bodies) > MAX_BODIES:
        raise SceneError("bodies", f"at most {MAX_BODIES} bodies")
    body_specs = tuple(_body(b, f"bodies[{i}]") for i, b in enumerate(bodies))
    named = {}
    for i, body in enumerate(body_specs):
        if body.name is not None and named.setdefault(body.name, i) != i:
            raise SceneError(f"bodies[{i}].name", f"{body.name!r} is already the name of bodies[{named[body.name]}]")
    joints = data.get("joints", [])
    if not isinstance(joints, list):
        raise SceneError("joints", "must be a list")
    joint_specs = tuple(_joint(j, f"joints[{i}]", len(body_specs), body_specs) for i, j in enumerate(joints))
    accumulate = _boolean(data.get("accumulate_impulses", True), "accumulate_impulses")
    solver = _solver_block(data.get("solver", {"method": "box2d-lite"}))
    if getattr(solver, "certify", False) and not accumulate:
        raise SceneError("solver.certify", "needs accumulate_impulses: the certificate judges accumulated impulses")
    return Scene(
        name=name,
        bodies=body_specs,
        joints=joint_specs,
        dt=check_number(data.get("dt", 1.0 / 60.0), "dt", positive=True, minimum=MIN_DT, maximum=1.0),
        iterations=_integer(data.get("iterations", 10), "iterations", minimum=0, maximum=MAX_ITERATIONS),
        gravity=check_vector(data.get("gravity", [0.0, -10.0]), "gravity"),
        accumulate_impulses=accumulate,
        warm_starting=_boolean(data.get("warm_starting", True), "warm_starting"),
        position_correction=_boolean(data.get("position_correction", True), "position_correction"),
        solver=solver,
    )


def read_json(path):
    """The raw mapping in a `.json` or `.json.gz` file."""
    path = Path(path)
    opener = gzip.open if path.name.endswith(".gz") else open
    with opener(path, "rt", encoding="utf-8") as fh:
        return json.load(fh)


def write_json(data, path):
    path = Path(path)
    opener = gzip.open if path.name.endswith(".gz") else open
    with opener(path, "wt", encoding="utf-8") as fh:
        json.dump(data, fh)


def load_scene_file(path):
    return scene_from_dict(read_json(path))


def save_scene(scene, path, frames=None):
    data = scene.to_dict()
    if frames is not None:
        data["steps"] = len(frames)
        data["frames"] = frames
    write_json(data, path)
