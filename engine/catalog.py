"""Built-in scenes by name: the Box2D-Lite demos, the seed paper's bomb scenarios, and families.

A name may carry its main parameter as a suffix: `pyramid_20` (rows), `tall_stack_30`
(boxes), `bomb_box_-25` (launch x in tenths of a metre, as the reference recordings name it).
"""
import math
import random
import re

from engine.scene import SceneError, scene_from_dict

DT = 1.0 / 60.0
STATIC = None


def body_data(size, mass, position, friction=0.2, rotation=0.0, velocity=(0.0, 0.0), angular_velocity=0.0):
    return {"size": list(size), "mass": mass, "friction": friction, "position": list(position),
            "rotation": rotation, "velocity": list(velocity), "angular_velocity": angular_velocity}


def _ground():
    return body_data((100.0, 20.0), STATIC, (0.0, -10.0))


def scene_data(name, bodies, joints=()):
    return {"format": "impulse-scene/1", "name": name, "dt": DT, "iterations": 10,
            "gravity": [0.0, -10.0], "accumulate_impulses": True, "warm_starting": True,
            "position_correction": True, "bodies": list(bodies), "joints": list(joints)}


def joint_data(body1, body2, anchor, softness=0.0, bias_factor=0.2):
    return {"body1": body1, "body2": body2, "anchor": list(anchor), "softness": softness,
            "bias_factor": bias_factor}


def _soft_joint_params(mass, frequency_hz, damping_ratio, dt=DT):
    """Box2D-Lite's spring-damper joints: softness and bias factor from a frequency and damping."""
    omega = 2.0 * math.pi * frequency_hz
    d = 2.0 * mass * damping_ratio * omega
    k = mass * omega * omega
    return 1.0 / (d + dt * k), dt * k / (d + dt * k)


def _pyramid_bodies(rows):
    """Box2D-Lite's pyramid: rows of 1 m, 10 kg boxes, each row 0.5625 m in and 2 m up."""
    bodies = []
    x = [-6.0, 0.75]
    for i in range(rows):
        y = list(x)
        for _ in range(i, rows):
            bodies.append(body_data((1.0, 1.0), 10.0, y))
            y = [y[0] + 1.125, y[1] + 0.0]
        x = [x[0] + 0.5625, x[1] + 2.0]
    return bodies


def _bomb(x, y, rotation, spin, speed):
    """The demo's bomb: a 1 m, 50 kg box launched from (x, y) towards the origin."""
    return body_data((1.0, 1.0), 50.0, (x, y), rotation=rotation,
                 velocity=(-speed * x, -speed * y), angular_velocity=spin)


# ------------------------------------------------------------------- Box2D-Lite demos


def single_box():
    return scene_data("single_box", [_ground(), body_data((1.0, 1.0), 200.0, (0.0, 4.0))])


def pendulum():
    return scene_data("pendulum", [_ground(), body_data((1.0, 1.0), 100.0, (9.0, 11.0))],
                  [joint_data(0, 1, (0.0, 11.0))])


def varying_friction():
    bodies = [
        _ground(),
        body_data((13.0, 0.25), STATIC, (-2.0, 11.0), rotation=-0.25),
        body_data((0.25, 1.0), STATIC, (5.25, 9.5)),
        body_data((13.0, 0.25), STATIC, (2.0, 7.0), rotation=0.25),
        body_data((0.25, 1.0), STATIC, (-5.25, 5.5)),
        body_data((13.0, 0.25), STATIC, (-2.0, 3.0), rotation=-0.25),
    ]
    for i, mu in enumerate((0.75, 0.5, 0.35, 0.1, 0.0)):
        bodies.append(body_data((0.5, 0.5), 25.0, (-7.5 + 2.0 * i, 14.0), friction=mu))
    return scene_data("varying_friction", bodies)


# The demo draws these x offsets at random; these are the recorded ones.
VERTICAL_STACK_OFFSETS = (0.05, -0.03, 0.08, -0.07, 0.01, 0.09, -0.02, -0.09, 0.04, -0.05)


def vertical_stack():
    bodies = [_ground()]
    for i, x in enumerate(VERTICAL_STACK_OFFSETS):
        bodies.append(body_data((1.0, 1.0), 1.0, (x, 0.51 + 1.05 * i)))
    return scene_data("vertical_stack", bodies)


def pyramid(rows=12):
    return scene_data("pyramid" if rows == 12 else f"pyramid_{rows}", [_ground()] + _pyramid_bodies(rows))


def teeter():
    bodies = [
        _ground(),
        body_data((12.0, 0.25), 100.0, (0.0, 1.0)),
        body_data((0.5, 0.5), 25.0, (-5.0, 2.0)),
        body_data((0.5, 0.5), 25.0, (-5.5, 2.0)),
        body_data((1.0, 1.0), 100.0, (5.5, 15.0)),
    ]
    return scene_data("teeter", bodies, [joint_data(0, 1, (0.0, 1.0))])


def bridge(planks=15):
    mass = 50.0
    softness, bias_factor = _soft_joint_params(mass, 2.0, 0.7)
    bodies = [_ground()]
    for i in range(planks):
        bodies.append(body_data((1.0, 0.25), mass, (-8.5 + 1.25 * i, 5.0)))
    joints = [joint_data(i, i + 1, (-9.125 + 1.25 * i, 5.0), softness, bias_factor) for i in range(planks)]
    joints.append(joint_data(planks, 0, (-9.125 + 1.25 * planks, 5.0), softness, bias_factor))
    return scene_data("bridge", bodies, joints)


def dominos():
    bodies = [_ground(), body_data((12.0, 0.5), STATIC, (-1.5, 10.0))]
    for i in range(10):
        bodies.append(body_data((0.2, 2.0), 10.0, (-6.0 + 1.0 * i, 11.125), friction=0.1))
    bodies.append(body_data((14.0, 0.5), STATIC, (1.0, 6.0), rotation=0.3))
    post = len(bodies)
    bodies.append(body_data((0.5, 3.0), STATIC, (-7.0, 4.0)))
    plank = len(bodies)
    bodies.append(body_data((12.0, 0.25), 20.0, (-0.9, 1.0)))
    swing = len(bodies)
    bodies.append(body_data((0.5, 0.5), 10.0, (-10.0, 15.0)))
    pivot_box = len(bodies)
    bodies.append(body_data((2.0, 2.0), 20.0, (6.0, 2.5), friction=0.1))
    bar = len(bodies)
    bodies.append(body_data((2.0, 0.2), 10.0, (6.0, 3.6)))
    joints = [
        joint_data(0, plank, (-2.0, 1.0)),
        joint_data(post, swing, (-7.0, 15.0)),
        joint_data(0, pivot_box, (6.0, 2.6)),
        joint_data(pivot_box, bar, (7.0, 3.5)),
    ]
    return scene_data("dominos", bodies, joints)


def multi_pendulum(links=15):
    mass = 10.0
    softness, bias_factor = _soft_joint_params(mass, 4.0, 0.7)
    y = 12.0
    bodies = [_ground()]
    joints = []
    for i in range(links):
        bodies.append(body_data((0.75, 0.25), mass, (0.5 + i, y)))
        joints.append(joint_data(i, i + 1, (float(i), y), softness, bias_factor))
    return scene_data("multi_pendulum", bodies, joints)


# ------------------------------------------------------------ the seed paper's scenarios


def bomb_box(x=0.0, y=15.0, rotation=0.0, spin=0.0, speed=1.5):
    """Scenario 1: the bomb into one 200 kg box resting on the ground."""
    return scene_data("bomb_box", [_ground(), body_data((1.0, 1.0), 200.0, (0.0, 0.5)),
                               _bomb(x, y, rotation, spin, speed)])


def bomb_stack(x=0.0, y=15.0, rotation=0.0, spin=0.0, speed=1.5, boxes=10):
    """Scenario 2: the bomb into an aligned stack of 1 kg boxes with 5 cm gaps."""
    bodies = [_ground()] + [body_data((1.0, 1.0), 1.0, (0.0, 0.51 + 1.05 * i)) for i in range(boxes)]
    return scene_data("bomb_stack", bodies + [_bomb(x, y, rotation, spin, speed)])


def bomb_pyramid(x=0.0, y=25.0, rotation=0.0, spin=0.0, speed=1.5, rows=11):
    """Scenario 3 with a bomb: the 11-row pyramid (top at 20.75 m) hit from above."""
    bodies = [_ground()] + _pyramid_bodies(rows) + [_bomb(x, y, rotation, spin, speed)]
    return scene_data("bomb_pyramid", bodies)


def tall_stack(boxes=20, gap=0.05, mass=1.0, jitter=0.0, seed=1):
    """A column of 1 m boxes, `gap` apart, aligned or (jitter > 0) each shifted sideways by a
    seeded random amount of up to `jitter` m."""
    shift = random.Random(seed)
    bodies = [_ground()] + [body_data((1.0, 1.0), mass, (shift.uniform(-jitter, jitter) if jitter else 0.0,
                                                     0.5 + gap + (1.0 + gap) * i)) for i in range(boxes)]
    return scene_data(f"tall_stack_{boxes}", bodies)


# ---------------------------------------------------- hard cases (METRICS.md section 5)
# Each starts at rest in its intended configuration (boxes touching, no gaps) unless the
# case is about motion, so "where it should come to rest" is where it starts.


def heavy_on_light(ratio=100.0, light=1.0):
    """Mass ratio: a 1 m box of `ratio` x `light` kg resting on a 1 m box of `light` kg."""
    return scene_data("heavy_on_light", [_ground(), body_data((1.0, 1.0), light, (0.0, 0.5)),
                                     body_data((1.0, 1.0), ratio * light, (0.0, 1.5))])


def heavy_plank(mass=200.0, light=1.0):
    """Mass ratio: a 4 m x 0.5 m plank of `mass` kg on two 0.5 m boxes of `light` kg, 3 m apart."""
    bodies = [_ground(), body_data((0.5, 0.5), light, (-1.5, 0.25)), body_data((0.5, 0.5), light, (1.5, 0.25)),
              body_data((4.0, 0.5), mass, (0.0, 0.75))]
    return scene_data("heavy_plank", bodies)


def bullet(speed=100.0, mass=0.2, target_mass=20.0, distance=5.0):
    """A 0.2 m bullet fired horizontally at `speed` m/s into the middle of a 1 m box on the ground."""
    bodies = [_ground(), body_data((1.0, 1.0), target_mass, (0.0, 0.5)),
              body_data((0.2, 0.2), mass, (-distance, 0.5), velocity=(speed, 0.0))]
    return scene_data("bullet", bodies)


def overlap(percent=25.0, columns=3, rows=3):
    """Boxes created overlapping: a grid of 1 m boxes, each overlapping its neighbours (and the
    bottom row the ground) by `percent` % of its size."""
    step = 1.0 - percent / 100.0
    bodies = [_ground()]
    for row in range(rows):
        for col in range(columns):
            bodies.append(body_data((1.0, 1.0), 1.0, ((col - (columns - 1) / 2.0) * step, 0.5 - (1.0 - step) + row * step)))
    return scene_data("overlap", bodies)


def plates(thickness=0.05, count=10, width=2.0, mass=1.0):
    """Thin plates: `count` plates `thickness` m thick stacked flat on the ground."""
    bodies = [_ground()] + [body_data((width, thickness), mass, (0.0, thickness * (i + 0.5))) for i in range(count)]
    return scene_data("plates", bodies)


def hanging_chain(links=30, load=100.0, link_mass=1.0):
    """A chain of `links` 1 m links hanging from a fixed point, a box of `load` x `link_mass` kg
    at its end; it starts hanging straight, at rest (rigid joints, 0.1 m gaps between links)."""
    top = links + 5.0  # the load hangs clear of the ground
    bodies = [_ground()]
    joints = [joint_data(0, 1, (0.0, top))]
    for i in range(links):
        bodies.append(body_data((0.2, 0.9), link_mass, (0.0, top - 0.5 - i)))
        if i > 0:
            joints.append(joint_data(i, i + 1, (0.0, top - i)))
    bodies.append(body_data((1.0, 1.0), load * link_mass, (0.0, top - links - 0.55)))
    joints.append(joint_data(links, links + 1, (0.0, top - links)))
    return scene_data("hanging_chain", bodies, joints)


# name -> (builder, one-line description, name of the parameter a numeric suffix sets,
#          how to read the suffix)
CATALOG = {
    "single_box": (single_box, "Box2D-Lite demo 1: one box dropped on the ground", None, None),
    "pendulum": (pendulum, "demo 2: a box on a rigid point joint", None, None),
    "varying_friction": (varying_friction, "demo 3: five boxes sliding down ramps, friction 0.75 to 0", None, None),
    "vertical_stack": (vertical_stack, "demo 4: ten boxes stacked with small offsets", None, None),
    "pyramid": (pyramid, "demo 5: a pyramid of 12 rows (78 boxes); pyramid_N for N rows", "rows", int),
    "teeter": (teeter, "demo 6: a see-saw on a pivot joint, a box dropped on it", None, None),
    "bridge": (bridge, "demo 7: a suspension bridge of 15 planks on soft joints", "planks", int),
    "dominos": (dominos, "demo 8: dominos, a lever, a pendulum weight and a jointed wheel", None, None),
    "multi_pendulum": (multi_pendulum, "demo 9: a chain of 15 links on soft joints", "links", int),
    "bomb_box": (bomb_box, "seed paper scenario 1: a 50 kg bomb into one 200 kg box", "x", lambda s: int(s) / 10.0),
    "bomb_stack": (bomb_stack, "seed paper scenario 2: the bomb into a stack of 10 boxes", "x", lambda s: int(s) / 10.0),
    "bomb_pyramid": (bomb_pyramid, "seed paper scenario 3 with a bomb: the 11-row pyramid hit", "x", lambda s: int(s) / 10.0),
    "tall_stack": (tall_stack, "an aligned column of boxes; tall_stack_N for N boxes", "boxes", int),
    "heavy_on_light": (heavy_on_light, "hard case: a heavy box on a light one; heavy_on_light_R for ratio R:1", "ratio", float),
    "heavy_plank": (heavy_plank, "hard case: a heavy plank on two 1 kg boxes; heavy_plank_M for M kg", "mass", float),
    "bullet": (bullet, "hard case: a small fast box into a box; bullet_S for S m/s", "speed", float),
    "overlap": (overlap, "hard case: a grid of boxes created overlapping; overlap_P for P %", "percent", float),
    "plates": (plates, "hard case: a stack of thin plates; plates_T for T cm thick", "thickness", lambda s: int(s) / 100.0),
    "hanging_chain": (hanging_chain, "hard case: a long chain holding a heavy box; hanging_chain_N for N links", "links", int),
}

_SUFFIX = re.compile(r"^(?P<base>[a-z_]+?)_(?P<value>-?\d+)$")


def _resolve(name):
    """(base name, params implied by a numeric suffix) or None if not in the catalog."""
    if name in CATALOG:
        return name, {}
    match = _SUFFIX.match(name)
    if match and match["base"] in CATALOG and CATALOG[match["base"]][2] is not None:
        _, _, param, parse = CATALOG[match["base"]]
        return match["base"], {param: parse(match["value"])}
    return None


def implied_params(name):
    """The parameters a catalog name's numeric suffix sets (`plates_0`: {"thickness": 0.0}), or {}."""
    resolved = _resolve(name)
    return dict(resolved[1]) if resolved is not None else {}


def is_builtin(name):
    return isinstance(name, str) and _resolve(name) is not None


def describe():
    """[(name, one-line description)] for every built-in scene family."""
    return [(name, entry[1]) for name, entry in CATALOG.items()]


def scene_dict(name, params=None):
    """The impulse-scene/1 mapping of a built-in scene; params override its defaults."""
    resolved = _resolve(name)
    if resolved is None:
        raise SceneError("scene", f"unknown built-in scene {name!r}")
    base, implied = resolved
    builder = CATALOG[base][0]
    allowed = builder.__code__.co_varnames[: builder.__code__.co_argcount]
    defaults = dict(zip(allowed[len(allowed) - len(builder.__defaults__ or ()):], builder.__defaults__ or ()))
    # A name's suffix is checked like an explicit parameter: `pyramid_100000000` must not build.
    given = [("scene", key, value) for key, value in implied.items()]
    given += [(f"params.{key}", key, value) for key, value in (params or {}).items()]
    merged = {}
    for where, key, value in given:
        if key not in allowed:
            raise SceneError(where, f"unknown parameter (allowed: {', '.join(allowed) or 'none'})")
        expected = type(defaults[key])
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise SceneError(where, "must be a finite number")
        if expected is int:
            if float(value) != int(value) or not 1 <= value <= 200:
                raise SceneError(where, f"{key} must be an integer from 1 to 200")
            value = int(value)
        elif abs(value) > 1e4:
            raise SceneError(where, f"{key} must be within [-1e4, 1e4]")
        merged[key] = value
    data = builder(**merged)
    data["name"] = name
    return data


def build_scene(name, params=None):
    return scene_from_dict(scene_dict(name, params))


def solver_scene(name, method, options=None, params=None):
    """A built-in scene with the given method (and its solver options) in its solver block."""
    data = scene_dict(name, params)
    data["solver"] = {"method": method, **(options or {})}
    return scene_from_dict(data)
