"""Everything a world carries from one step to the next, as named NumPy arrays: what a snapshot
saves, what the state hash covers, and how it is put back (docs/DESIGN.md, snapshots).

The carriers: the bodies' poses and velocities, every arbiter with its accumulated impulses
(World.flat_arbiters), the joints (World.flat_joints), the sleeping islands (engine/islands.py),
the step count, and whatever the method and the contact solver keep across steps, through a
duck-typed contract on each:

    carried_state() -> {key: NumPy array or scalar}     copies; {} or absent: nothing carried
    restore_carried_state(state)                         checks it in full first (carried_value),
                                                         raising SnapshotError naming the key, and
                                                         changes nothing when it raises

The body block's other fields (sizes, masses, friction) and the joints' anchors follow from the
scene, which a snapshot carries beside these. The box2d-lite pair cache is not carried: it is
self-validating (engine/broadphase.py), and a world restored without it makes the same arbiters.
"""
import numpy as np

from engine.arbiters import LAYOUT, Arbiters
from engine.joints import JOINT_LAYOUT, Joints
from engine.scene import SceneError

# The columns of a world's bodies as carried (and as msgpack answers pack them).
BODY_COLUMNS = ("x", "y", "angle", "vx", "vy", "angular_velocity")
SLEEP_FIELDS = (("awake", np.bool_, ()), ("island", np.int64, ()), ("rest_time", np.float64, ()),
                ("rest_pos", np.float64, (2,)), ("rest_angle", np.float64, ()))
CARRIERS = ("method", "solver")


class SnapshotError(SceneError):
    """A snapshot (or a carrier's part of one) is invalid; `field` says where, e.g. `arbiters.body1[3]`."""


def layout():
    """The carried arrays' names, dtypes and shapes after the row axis, in order: what a
    snapshot's layout hash is taken over (a changed store changes it)."""
    rows = [("bodies", "<f8", (len(BODY_COLUMNS),))]
    for prefix, store in (("arbiters", LAYOUT), ("joints", JOINT_LAYOUT)):
        for k, name, _, shape in sorted(store.blocks, key=lambda block: store.record._fields.index(block[1])):
            rows.append((f"{prefix}.{name}", ("<f8", "<i8")[k], shape))
    rows += [(f"sleep.{name}", np.dtype(dtype).str, shape) for name, dtype, shape in SLEEP_FIELDS]
    return rows


def body_rows(world):
    """(bodies, 6) float64: x, y, angle, vx, vy, angular velocity (a new array)."""
    out = np.empty((world.n_bodies, len(BODY_COLUMNS)))
    out[:, 0:2] = world.pos
    out[:, 2] = world.angle
    out[:, 3:5] = world.vel
    out[:, 5] = world.angvel
    return out


def carried_views(world):
    """{name: array} of everything carried, views where the world holds them (read, never keep)."""
    out = {"bodies": body_rows(world)}
    arbiters = LAYOUT.views(world.flat_arbiters())
    out.update((f"arbiters.{name}", getattr(arbiters, name)) for name in Arbiters._fields)
    joints = JOINT_LAYOUT.views(world.flat_joints())
    out.update((f"joints.{name}", getattr(joints, name)) for name in Joints._fields)
    out.update(sleep_and_carriers(world))
    return out


def sleep_and_carriers(world):
    """{name: array} of the sleeping islands' arrays (views) and the method's and solver's carried
    state: what is carried besides the bodies, the arbiters and the joints."""
    out = {}
    if world.sleep is not None:
        out.update((f"sleep.{name}", getattr(world.sleep, name)) for name, _, _ in SLEEP_FIELDS)
    for prefix in CARRIERS:
        for key, value in _carried_by(getattr(world, prefix)).items():
            out[f"{prefix}.{key}"] = np.asarray(value)
    return out


def capture(world):
    """{name: array}: copies of everything carried."""
    return {name: np.array(value, copy=True) for name, value in carried_views(world).items()}


def apply(world, arrays):
    """Put captured (and checked: engine/snapshot_checks.py) arrays into `world`, which must be
    of the same scene. The method's and solver's parts go first, each checked by its carrier;
    if one refuses, the other's is put back and the world is as it was (SnapshotError)."""
    _apply_carriers(world, arrays)
    bodies = arrays["bodies"]
    world.pos = bodies[:, 0:2]
    world.angle = bodies[:, 2]
    world.vel = bodies[:, 3:5]
    world.angvel = bodies[:, 5]
    world.set_flat_arbiters(LAYOUT.to_flat(Arbiters(**_part(arrays, "arbiters"))))
    world.joints = Joints(**_part(arrays, "joints"))
    if world.sleep is not None:
        for name, value in _part(arrays, "sleep").items():
            getattr(world.sleep, name)[...] = value
    world.last_stats = {}


def carried_value(state, key, dtype, shape=None, minimum=None, maximum=None):
    """state[key] as an array of `dtype` (and `shape`, None entries any length), finite and
    within [minimum, maximum]: the check a carrier's restore_carried_state makes of each value.
    SnapshotError naming the key otherwise."""
    if key not in state:
        raise SnapshotError(key, "is missing")
    value = np.asarray(state[key])
    if value.dtype != np.dtype(dtype):
        raise SnapshotError(key, f"must be {np.dtype(dtype).name}, got {value.dtype.name}")
    if shape is not None and (value.ndim != len(shape) or any(s is not None and s != v
                                                               for s, v in zip(shape, value.shape))):
        raise SnapshotError(key, f"must have shape {list(shape)}, got {list(value.shape)}")
    if value.dtype.kind == "f" and not np.isfinite(value).all():
        raise SnapshotError(key, "must be finite")
    if minimum is not None and value.size and value.min() < minimum:
        raise SnapshotError(key, f"must be at least {minimum}")
    if maximum is not None and value.size and value.max() > maximum:
        raise SnapshotError(key, f"must be at most {maximum}")
    return value


def carried_keys(state, keys):
    """SnapshotError for a key of `state` not in `keys` (a carrier's restore checks this too)."""
    for key in state:
        if key not in keys:
            raise SnapshotError(str(key), f"unknown (carried: {', '.join(keys)})")


def _carried_by(carrier):
    take = getattr(carrier, "carried_state", None)
    return take() if take is not None else {}


def _part(arrays, prefix):
    start = f"{prefix}."
    return {name[len(start):]: value for name, value in arrays.items() if name.startswith(start)}


def _apply_carriers(world, arrays):
    done = []
    try:
        for prefix in CARRIERS:
            carrier = getattr(world, prefix)
            state = _part(arrays, prefix)
            restore = getattr(carrier, "restore_carried_state", None)
            if restore is None:
                if state:
                    raise SnapshotError(f"{prefix}.{next(iter(state))}", f"this world's {prefix} carries no state")
                continue
            before = carrier.carried_state()
            try:
                restore(state)
            except SnapshotError as exc:
                raise SnapshotError(f"{prefix}.{exc.field}", exc.message) from None
            done.append((restore, before))
    except SnapshotError:
        for restore, before in reversed(done):
            restore(before)
        raise
