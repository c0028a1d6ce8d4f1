"""The checks a snapshot's arrays pass before any world takes them: shapes, finiteness, index
ranges and consistency with the snapshot's own scene (docs/DESIGN.md, snapshots).

A snapshot is untrusted input, and its checksum proves only that nothing was changed by
accident, so every number is checked as a hand-made one would be: an arbiter naming a body
that does not exist, or joining two static ones, or out of Box2D-Lite's order, impulses that
are not finite, joints that are not the scene's. Each failure is a SnapshotError naming the
array and the first bad row (`arbiters.body1[3]`).
"""
import numpy as np

from engine.arbiters import LAYOUT
from engine.carried import SLEEP_FIELDS, SnapshotError
from engine.islands import AWAKE
from engine.joints import JOINT_LAYOUT, make_joints

# A contact's feature id packs four 3-bit edge numbers (engine/collide.py).
FEATURE_LIMIT = 1 << 12
# A collided normal is a unit vector up to the rounding of a rotation.
NORMAL_TOLERANCE = 1e-9
MAX_STEP = 2 ** 53  # a step count whose time step * dt is still exact in a float


def check(scene, arrays, max_arbiters):
    """Every engine array of a decoded snapshot against `scene` (engine.scene.Scene); the
    method's and solver's parts are checked by their carriers when restored."""
    n = len(scene.bodies)
    inv_mass = np.array([0.0 if b.mass is None else 1.0 / b.mass for b in scene.bodies])
    _shape(arrays, "bodies", (n, 6))
    _finite(arrays, "bodies")
    _arbiters(arrays, scene, inv_mass, max_arbiters)
    _joints(arrays, scene)
    if scene.solver.sleep:
        _sleep(arrays, n, inv_mass != 0.0)


def check_step(step, time, dt):
    if isinstance(step, bool) or not isinstance(step, int) or not 0 <= step <= MAX_STEP:
        raise SnapshotError("step", f"must be an integer from 0 to {MAX_STEP}")
    if isinstance(time, bool) or not isinstance(time, (int, float)) or time != step * dt:
        raise SnapshotError("time", "must be step x the scene's dt, as the world reports it")


def expected_names(scene):
    """The engine arrays a snapshot of `scene` holds."""
    names = ["bodies"] + [f"arbiters.{name}" for name in LAYOUT.record._fields]
    names += [f"joints.{name}" for name in JOINT_LAYOUT.record._fields]
    if scene.solver.sleep:
        names += [f"sleep.{name}" for name, _, _ in SLEEP_FIELDS]
    return names


def _arbiters(arrays, scene, inv_mass, max_arbiters):
    count = arrays["arbiters.body1"].shape[0]
    if count > max_arbiters:
        raise SnapshotError("arbiters.body1", f"{count} arbiters; this server takes at most {max_arbiters}")
    for _, name, _, shape in LAYOUT.blocks:
        _shape(arrays, f"arbiters.{name}", (count, *shape))
        _finite(arrays, f"arbiters.{name}")
    body1, body2 = arrays["arbiters.body1"], arrays["arbiters.body2"]
    n = inv_mass.shape[0]
    _where(arrays, "arbiters.body1", (body1 < 0) | (body1 >= n), f"must be a body index from 0 to {n - 1}")
    _where(arrays, "arbiters.body2", (body2 <= body1) | (body2 >= n),
           f"must be a body index above body1 and below {n}")
    _where(arrays, "arbiters.body2", (inv_mass[body1] == 0.0) & (inv_mass[body2] == 0.0),
           "joins two static bodies, which never collide")
    key = body1 * n + body2
    _where(arrays, "arbiters.body1", np.concatenate([[False], key[1:] <= key[:-1]]),
           "out of order: arbiters are sorted by (body1, body2), each pair once")
    _where(arrays, "arbiters.count", (arrays["arbiters.count"] < 1) | (arrays["arbiters.count"] > 2),
           "must be 1 or 2 (contact points in use)")
    feature = arrays["arbiters.feature"]
    _where(arrays, "arbiters.feature", ((feature < 0) | (feature >= FEATURE_LIMIT)).any(axis=1),
           f"must be feature ids from 0 to {FEATURE_LIMIT - 1}")
    friction = np.array([b.friction for b in scene.bodies])
    _where(arrays, "arbiters.friction", arrays["arbiters.friction"] != np.sqrt(friction[body1] * friction[body2]),
           "must be sqrt(friction1 x friction2) of its bodies in the scene")
    normal = arrays["arbiters.normal"]
    _where(arrays, "arbiters.normal", np.abs(normal[:, 0] ** 2 + normal[:, 1] ** 2 - 1.0) > NORMAL_TOLERANCE,
           "must be a unit vector")


def _joints(arrays, scene):
    n = len(scene.joints)
    initial = make_joints(scene.joints, np.array([b.position for b in scene.bodies]).reshape(-1, 2),
                          np.array([b.rotation for b in scene.bodies]))
    for _, name, _, shape in JOINT_LAYOUT.blocks:
        _shape(arrays, f"joints.{name}", (n, *shape))
        _finite(arrays, f"joints.{name}")
    for name in ("body1", "body2", "local1", "local2", "softness", "bias_factor"):
        given, fixed = arrays[f"joints.{name}"], getattr(initial, name)
        differs = (given != fixed).reshape(n, -1).any(axis=1) if n else np.zeros(0, np.bool_)
        _where(arrays, f"joints.{name}", differs, "must be the scene's (joints keep their bodies and anchors)")


def _sleep(arrays, n, dynamic):
    for name, _, shape in SLEEP_FIELDS:
        _shape(arrays, f"sleep.{name}", (n, *shape))
        _finite(arrays, f"sleep.{name}")
    awake, island = arrays["sleep.awake"], arrays["sleep.island"]
    _where(arrays, "sleep.awake", awake & ~dynamic, "a static body is never awake")
    _where(arrays, "sleep.island", (island < AWAKE) | (island >= n), f"must be -1 (awake) or a body index below {n}")
    _where(arrays, "sleep.island", (island != AWAKE) & ~dynamic, "a static body is in no island")
    _where(arrays, "sleep.island", dynamic & (awake != (island == AWAKE)),
           "a dynamic body is awake exactly when it is in no sleeping island (-1)")
    asleep = island != AWAKE
    _where(arrays, "sleep.island", asleep & (island[np.where(asleep, island, 0)] != island),
           "names its island by its root, a sleeping body of the same island")
    _where(arrays, "sleep.rest_time", arrays["sleep.rest_time"] < 0.0, "must be at least 0")


def _shape(arrays, name, shape):
    value = arrays[name]
    if value.shape != tuple(shape):
        raise SnapshotError(name, f"must have shape {list(shape)}, got {list(value.shape)}")


def _finite(arrays, name):
    value = arrays[name]
    if value.dtype.kind == "f":
        finite = np.isfinite(value)
        rows = finite.reshape(finite.shape[0], -1).all(axis=1) if value.size else np.ones(0, np.bool_)
        _where(arrays, name, ~rows, "must be finite")


def _where(arrays, name, bad, message):
    """SnapshotError at the first row where `bad` holds."""
    if bad.any():
        raise SnapshotError(f"{name}[{int(np.flatnonzero(bad)[0])}]", message)
