"""Snapshots: a world's complete state as a versioned, checksummed document, taken and restored so
that the restored world continues bit for bit as the original would have; and the state hash
(docs/DESIGN.md, snapshots).

    snap = take(world, info={"solver": "analytic"})
    doc = encode(snap)                          # JSON-ready (arrays as base64); binary=True: bytes
    twin = world_from(decode(doc, max_bodies=2000, max_arbiters=10000))
    state_hash(twin) == state_hash(world)       # and every step after

A document: {"format", "layout", "checksum", "step", "time", "scene" (the impulse-scene/1 text),
"world" (the caller's strings: scene label, solver kind, model version), "bodies", "arbiters",
"joints", "sleep", "method", "solver"}, each array {"dtype", "shape", "data"}, data little-endian
bytes (base64 text in JSON). `layout` hashes the engine's stores, so a snapshot from another
layout is refused rather than misread; `checksum` is SHA-256 over the content (the scene text,
the strings, every array's name, dtype, shape and bytes), so it does not depend on how the
document was written. The scene travels as text so that its checksum is over bytes as given,
and a scene restored before is recognised by its text and not validated again. Nothing is ever
unpickled: decode builds arrays from bytes of a known dtype and checks every one
(engine/snapshot_checks.py).
"""
import base64
import binascii
import hashlib
import json
import math
import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from engine import carried, snapshot_checks
from engine.carried import SnapshotError
from engine.scene import Scene, SceneError, scene_from_dict
from engine.world import World

FORMAT = "hybrid-impulse-snapshot/1"
LAYOUT_HASH = hashlib.blake2b(json.dumps([FORMAT, carried.layout()]).encode(), digest_size=8).hexdigest()
TOP_KEYS = ("format", "layout", "checksum", "step", "time", "scene", "world", "bodies", "arbiters", "joints", "sleep",
            "method", "solver")
# The dtypes a method's or solver's carried arrays may have, and the most dimensions.
CARRIER_DTYPES = ("<f8", "<i8", "|b1")
CARRIER_NDIM = 2
# The caller's strings: at most this many, each at most this long.
MAX_INFO, MAX_INFO_CHARS = 8, 200
# Scenes recognised by their text without validating them again (branching restores one scene often):
# at most this many, of at most this many characters each (8 MiB in all).
KNOWN_SCENES, KNOWN_SCENE_CHARS = 64, 128 * 1024


@dataclass
class Snapshot:
    """A world's state at one step: its scene, the carried arrays (engine/carried.py) and the
    caller's strings (`info`: what built the world's solver, which the engine does not know)."""

    scene: Scene
    step: int
    arrays: dict
    info: dict = field(default_factory=dict)
    scene_text: str = None  # the scene's impulse-scene/1 text (None: written from `scene` when needed)

    def __post_init__(self):
        if self.scene_text is None:
            self.scene_text = scene_text(self.scene)

    @property
    def time(self):
        return self.step * self.scene.dt

    def is_finite(self):
        return all(np.isfinite(a).all() for a in self.arrays.values() if a.dtype.kind == "f")


def take(world, info=None):
    """The world's snapshot now (copies: the world may step on)."""
    return Snapshot(world.scene, world.step_count, carried.capture(world), dict(info or {}))


def restore(world, snap):
    """Put `snap` into `world` (built from the same scene, with a solver like the original's):
    the engine arrays are checked first, then the method and solver take their parts; on a
    SnapshotError the world is as it was."""
    if world.scene is not snap.scene and world.scene != snap.scene:
        raise SnapshotError("scene", "is not this world's scene")
    snapshot_checks.check(snap.scene, snap.arrays, max_arbiters=np.inf)
    carried.apply(world, snap.arrays)
    world.step_count = snap.step


def world_from(snap, solver=None):
    """A new World of the snapshot's scene (and `solver`, None: the method's own) in its state."""
    world = World(snap.scene, solver=solver)
    carried.apply(world, snap.arrays)
    world.step_count = snap.step
    return world


# ------------------------------------------------------------------ the state hash

_SCENE_TEXTS = {}  # id(scene) -> (weak reference, its text, the text's digest): a scene is written once
_KNOWN = OrderedDict()  # scene text -> Scene, the most recently decoded last
_KNOWN_LOCK = threading.Lock()  # decode runs on several service threads


def state_hash(world):
    """A hash of everything the next step depends on (the scene, the solver's kind and model, every
    carried array; not the step count): equal hashes mean equal continuations. 32 hex digits.

    It reads the stores whole (the body block, the arbiters' and the joints' flat stores), which
    hold exactly the carried arrays' bits in the layout LAYOUT_HASH names, plus what the scene
    fixes: a few buffer updates, where a snapshot's named arrays are some forty."""
    h = hashlib.blake2b(digest_size=16)
    solver = world.solver
    h.update(f"{LAYOUT_HASH}|{type(solver).__name__}|{getattr(solver, 'model_version', None)}|"
             f"{scene_digest(world.scene)}|".encode())
    h.update(world.body_block)
    h.update(world.flat_arbiters())
    h.update(world.flat_joints())
    rest = {}
    if world.sleep is not None:
        rest.update((f"sleep.{name}", getattr(world.sleep, name)) for name, _, _ in carried.SLEEP_FIELDS)
    for prefix in carried.CARRIERS:
        take_state = getattr(getattr(world, prefix), "carried_state", None)
        if take_state is not None:
            rest.update((f"{prefix}.{key}", np.asarray(value)) for key, value in take_state().items())
    _update(h, rest)
    return h.hexdigest()


def scene_text(scene):
    """The scene's impulse-scene/1 mapping as canonical JSON text (kept per scene object)."""
    return _scene_memo(scene)[1]


def scene_digest(scene):
    """SHA-256 of scene_text(scene), hex (kept with it)."""
    return _scene_memo(scene)[2]


def _scene_memo(scene):
    kept = _SCENE_TEXTS.get(id(scene))
    if kept is not None and kept[0]() is scene:
        return kept
    text = json.dumps(scene.to_dict(), sort_keys=True, separators=(",", ":"), allow_nan=False)
    key = id(scene)
    kept = _SCENE_TEXTS[key] = (weakref.ref(scene, lambda _ref: _SCENE_TEXTS.pop(key, None)), text,
                                hashlib.sha256(text.encode()).hexdigest())
    return kept


def checksum(snap):
    """SHA-256 over the snapshot's content, however its document was written."""
    header = {"format": FORMAT, "layout": LAYOUT_HASH, "step": snap.step, "time": snap.time, "world": snap.info}
    h = hashlib.sha256(json.dumps(header, sort_keys=True, separators=(",", ":")).encode())
    h.update(snap.scene_text.encode())
    _update(h, snap.arrays)
    return h.hexdigest()


def _update(h, arrays):
    for name in sorted(arrays):
        value = arrays[name]
        h.update(f"{name}|{value.dtype.str}|{list(value.shape)}\0".encode())
        h.update(value.tobytes())


# ------------------------------------------------------------------ documents


def encode(snap, binary=False):
    """The snapshot as a document: arrays' data as base64 text (JSON), or bytes (binary=True: msgpack)."""
    parts = {"bodies": None, "arbiters": {}, "joints": {}, "sleep": None if not snap.scene.solver.sleep else {},
             "method": {}, "solver": {}}
    for name, value in snap.arrays.items():
        prefix, _, key = name.partition(".")
        entry = _array_entry(value, binary)
        if key:
            parts[prefix][key] = entry
        else:
            parts[prefix] = entry
    return {"format": FORMAT, "layout": LAYOUT_HASH, "checksum": checksum(snap), "step": snap.step,
            "time": snap.time, "scene": snap.scene_text, "world": dict(snap.info), **parts}


def _array_entry(value, binary):
    value = np.asarray(value, dtype=value.dtype.newbyteorder("<"))
    data = value.tobytes()  # C order, whatever the array's
    return {"dtype": value.dtype.str, "shape": list(value.shape),
            "data": data if binary else base64.b64encode(data).decode("ascii")}


def decode(doc, *, max_bodies, max_arbiters):
    """A Snapshot from a document (either form), checked in full: version, layout, the scene,
    the strings, every array's dtype, shape and size, the checksum, then the arrays' content.
    SnapshotError naming the field (`arbiters.body1[3]`) otherwise."""
    if not isinstance(doc, dict):
        raise SnapshotError("", "must be an object (a snapshot document)")
    for key in doc:
        if key not in TOP_KEYS:
            raise SnapshotError(str(key)[:64], f"unknown key (a snapshot has: {', '.join(TOP_KEYS)})")
    for key in TOP_KEYS:
        if key not in doc:
            raise SnapshotError(key, "is missing")
    if doc["format"] != FORMAT:
        raise SnapshotError("format", f"must be {FORMAT!r}: this version reads only its own snapshots")
    if doc["layout"] != LAYOUT_HASH:
        raise SnapshotError("layout", f"must be {LAYOUT_HASH!r}: the snapshot was written by an engine whose stores "
                                      "differ from this one's")
    if not isinstance(doc["checksum"], str):
        raise SnapshotError("checksum", "must be a string")
    scene = scene_of_text(doc["scene"], max_bodies)
    snapshot_checks.check_step(doc["step"], doc["time"], scene.dt)
    info = checked_info(doc["world"])
    arrays = _arrays(doc, scene, max_arbiters)
    snap = Snapshot(scene, doc["step"], arrays, info, doc["scene"])
    if doc["checksum"] != checksum(snap):
        raise SnapshotError("checksum", "does not match the snapshot's content: it was changed or cut short")
    snapshot_checks.check(scene, arrays, max_arbiters)
    return snap


def scene_of_text(text, max_bodies):
    """The Scene of a snapshot's scene text: one decoded before, or parsed and validated now."""
    if not isinstance(text, str):
        raise SnapshotError("scene", "must be the scene's impulse-scene/1 text (a string)")
    with _KNOWN_LOCK:
        known = _KNOWN.get(text)
        if known is not None:
            _KNOWN.move_to_end(text)
    if known is not None:
        if len(known.bodies) > max_bodies:
            raise SnapshotError("scene.bodies", f"{len(known.bodies)} bodies; this server takes at most {max_bodies}")
        return known
    try:
        data = json.loads(text, parse_constant=_refuse_constant, parse_int=_bounded_int)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError is a ValueError; so is a 5000-digit integer
        raise SnapshotError("scene", f"must be JSON text: {str(exc)[:120]}") from None
    bodies = data.get("bodies") if isinstance(data, dict) else None
    if isinstance(bodies, list) and len(bodies) > max_bodies:
        raise SnapshotError("scene.bodies", f"{len(bodies)} bodies; this server takes at most {max_bodies}")
    try:
        scene = scene_from_dict(data)
    except SceneError as exc:
        raise SnapshotError(f"scene.{exc.field}" if exc.field else "scene", exc.message) from None
    except (OverflowError, RecursionError, TypeError):  # e.g. a 400-digit integer where a float goes
        raise SnapshotError("scene", "holds a value no scene field can take") from None
    if len(text) <= KNOWN_SCENE_CHARS:
        with _KNOWN_LOCK:
            _KNOWN[text] = scene
            if len(_KNOWN) > KNOWN_SCENES:
                _KNOWN.popitem(last=False)
    return scene


def _refuse_constant(name):
    raise ValueError(f"{name} is not a number JSON allows")


def _bounded_int(text):
    """An integer literal, or infinity past the float range (the scene's checks then name its field)."""
    value = int(text)
    return value if abs(value) < 2 ** 1024 else math.inf


def checked_info(data):
    """The caller's strings of a snapshot (its `world`), checked."""
    if not isinstance(data, dict) or len(data) > MAX_INFO:
        raise SnapshotError("world", f"must be an object of at most {MAX_INFO} strings")
    for key, value in data.items():
        if not (isinstance(key, str) and len(key) <= 64 and key.isidentifier()):
            raise SnapshotError("world", "keys must be words of at most 64 characters")
        if value is not None and not (isinstance(value, str) and len(value) <= MAX_INFO_CHARS):
            raise SnapshotError(f"world.{key}", f"must be a string of at most {MAX_INFO_CHARS} characters, or null")
    return dict(data)


def _arrays(doc, scene, max_arbiters):
    """{name: array} from the document's array entries: the engine's exactly, and the carriers'."""
    expected = {name: dtype for name, dtype, _ in carried.layout()}
    wanted = snapshot_checks.expected_names(scene)
    cap = entry_cap(scene, max_arbiters)
    out = {}
    for prefix in ("bodies", "arbiters", "joints", "sleep", "method", "solver"):
        part = doc[prefix]
        if prefix == "bodies":
            out["bodies"] = array_of_entry(part, "bodies", expected["bodies"], cap * 6)
            continue
        if prefix == "sleep" and not scene.solver.sleep:
            if part is not None:
                raise SnapshotError("sleep", "must be null: the scene does not sleep")
            continue
        if not isinstance(part, dict):
            raise SnapshotError(prefix, "must be an object of arrays")
        for key, entry in part.items():
            name = f"{prefix}.{key}"
            if prefix in carried.CARRIERS:
                if not (isinstance(key, str) and key.isidentifier() and len(key) <= 64):
                    raise SnapshotError(prefix, "keys must be words of at most 64 characters")
                out[name] = array_of_entry(entry, name, None, cap)
            elif name not in expected:
                raise SnapshotError(name, "unknown array")
            else:
                out[name] = array_of_entry(entry, name, expected[name], cap * 8)
    for name in wanted:
        if name not in out:
            raise SnapshotError(name, "is missing")
    return out


def entry_cap(scene, max_arbiters):
    """The most numbers a carrier's array holds for `scene` (a few per body and per arbiter); the
    engine's arrays hold at most 8 times this."""
    return 4 * (len(scene.bodies) + max_arbiters + len(scene.joints)) + 64


def array_of_entry(entry, where, dtype, cap):
    """One array entry decoded: {"dtype", "shape", "data"} with data of exactly the size they give."""
    if not isinstance(entry, dict) or set(entry) != {"dtype", "shape", "data"}:
        raise SnapshotError(where, "must be an array entry: {\"dtype\", \"shape\", \"data\"}")
    if dtype is not None and entry["dtype"] != dtype:
        raise SnapshotError(f"{where}.dtype", f"must be {dtype!r}")
    if dtype is None and entry["dtype"] not in CARRIER_DTYPES:
        raise SnapshotError(f"{where}.dtype", f"must be one of {', '.join(CARRIER_DTYPES)}")
    shape = entry["shape"]
    if (not isinstance(shape, list) or len(shape) > 3 or (dtype is None and len(shape) > CARRIER_NDIM)
            or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= cap for s in shape)):
        raise SnapshotError(f"{where}.shape", f"must be a list of at most 3 sizes from 0 to {cap}")
    size = int(np.prod(shape, dtype=np.int64))
    if size > cap:
        raise SnapshotError(f"{where}.shape", f"holds {size} numbers; at most {cap} here")
    data = entry["data"]
    if isinstance(data, str):
        try:
            data = base64.b64decode(data.encode("ascii"), validate=True)
        except (binascii.Error, UnicodeEncodeError, ValueError):
            raise SnapshotError(f"{where}.data", "must be base64 text") from None
    elif not isinstance(data, (bytes, bytearray)):
        raise SnapshotError(f"{where}.data", "must be base64 text (JSON) or bytes (msgpack)")
    kind = np.dtype(entry["dtype"])
    if len(data) != size * kind.itemsize:
        raise SnapshotError(f"{where}.data", f"must hold {size * kind.itemsize} bytes for its shape, got {len(data)}")
    value = np.frombuffer(data, dtype=kind).reshape(shape)
    if kind == np.bool_ and value.view(np.uint8).max(initial=0) > 1:
        raise SnapshotError(f"{where}.data", "a boolean is the byte 0 or 1")
    return value.astype(kind.newbyteorder("="), copy=True)
