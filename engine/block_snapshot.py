"""A snapshot as the engine's own blocks: the record a shard keeps at the end of every request
(service/world_keeper.py), read back when another shard takes its worlds over.

It holds what a snapshot document holds (engine/snapshot.py), under the same layout hash and
checked by the same checks on the way back, but packed as the world stores it: the bodies'
(n, 6) rows, the arbiters' and the joints' flat stores (engine/arbiters.py, engine/joints.py),
then the sleeping islands' and the carriers' arrays. A document writes some thirty named arrays,
each with its own entry and checksum line, which cost about as much as a small world's whole
request; this writes five or so, for a fifth of that (docs/notes/2026-12-25-past-one-process.md).

    record = write(world, {"solver": "analytic"})      # msgpack bytes, or None if not finite
    snap = read(record, max_bodies=2000, max_arbiters=10000)
    world_from(snap)                                    # continues as `world` would
"""
import hashlib
import json

import msgpack
import numpy as np

from engine import snapshot, snapshot_checks
from engine.arbiters import LAYOUT
from engine.carried import SLEEP_FIELDS, SnapshotError, body_rows, sleep_and_carriers
from engine.joints import JOINT_LAYOUT

FORMAT = "hybrid-impulse-blocks/1"
KEYS = ("format", "layout", "checksum", "step", "scene", "world", "parts")
STORES = {"arbiters": LAYOUT, "joints": JOINT_LAYOUT}  # the flat stores' parts and their layouts


def write(world, info):
    """The world's record now (msgpack bytes), with the caller's strings; None if its state is
    not finite (a record holds finite numbers only, as a document does)."""
    parts = {"bodies": body_rows(world), "arbiters": world.flat_arbiters(), "joints": world.flat_joints(),
             **sleep_and_carriers(world)}
    if not all(np.isfinite(value).all() for value in _floats(parts)):
        return None
    entries = {name: {"dtype": value.dtype.str, "shape": list(value.shape), "data": value.tobytes()}
               for name, value in parts.items()}
    digest = checksum(world.step_count, info, snapshot.scene_digest(world.scene), entries)
    return msgpack.packb({"format": FORMAT, "layout": snapshot.LAYOUT_HASH, "checksum": digest,
                          "step": world.step_count, "scene": snapshot.scene_text(world.scene), "world": dict(info),
                          "parts": entries}, use_bin_type=True)


def read(record, *, max_bodies, max_arbiters):
    """The Snapshot of a record, checked in full as a document's is (engine/snapshot.decode):
    SnapshotError naming the field otherwise."""
    try:
        doc = msgpack.unpackb(record, raw=False)
    except (ValueError, msgpack.UnpackException):
        raise SnapshotError("", "is not a record (msgpack)") from None
    if not isinstance(doc, dict) or set(doc) != set(KEYS):
        raise SnapshotError("", f"must be a record of {', '.join(KEYS)}")
    if doc["format"] != FORMAT:
        raise SnapshotError("format", f"must be {FORMAT!r}")
    if doc["layout"] != snapshot.LAYOUT_HASH:
        raise SnapshotError("layout", f"must be {snapshot.LAYOUT_HASH!r}: written by an engine whose stores differ")
    scene = snapshot.scene_of_text(doc["scene"], max_bodies)
    step = doc["step"]
    exact = isinstance(step, int) and 0 <= step <= snapshot_checks.MAX_STEP  # else check_step refuses it
    snapshot_checks.check_step(step, step * scene.dt if exact else None, scene.dt)
    info = snapshot.checked_info(doc["world"])
    parts = _parts(doc["parts"], scene, max_arbiters)  # each entry checked: its dtype, shape and size agree
    if doc["checksum"] != checksum(step, info, hashlib.sha256(doc["scene"].encode()).hexdigest(), doc["parts"]):
        raise SnapshotError("checksum", "does not match the record's content: it was changed or cut short")
    arrays = {"bodies": parts.pop("bodies")}
    for prefix, store in STORES.items():
        flat = parts.pop(prefix)
        if flat.ndim != 1 or flat.shape[0] % store.width:
            raise SnapshotError(prefix, f"must be a flat store of rows of {store.width} numbers")
        views = store.views(flat)
        arrays.update((f"{prefix}.{name}", getattr(views, name)) for name in store.record._fields)
    arrays.update(parts)
    for name in snapshot_checks.expected_names(scene):
        if name not in arrays:
            raise SnapshotError(name, "is missing")
    snapshot_checks.check(scene, arrays, max_arbiters)
    return snapshot.Snapshot(scene, step, arrays, info, doc["scene"])


def _parts(entries, scene, max_arbiters):
    """{name: array} of the record's entries, each of the dtype its name takes."""
    if not isinstance(entries, dict):
        raise SnapshotError("parts", "must be an object of arrays")
    cap = snapshot.entry_cap(scene, max_arbiters)
    blocks = {"bodies": 6 * len(scene.bodies), "arbiters": max_arbiters * LAYOUT.width,
              "joints": len(scene.joints) * JOINT_LAYOUT.width}
    sleep = {f"sleep.{name}": np.dtype(dtype).str for name, dtype, _ in SLEEP_FIELDS} if scene.solver.sleep else {}
    out = {}
    for name, entry in entries.items():
        if isinstance(entry, dict) and not isinstance(entry.get("data"), bytes):
            raise SnapshotError(f"parts.{str(name)[:64]}.data", "must be bytes (a record is msgpack)")
        prefix, _, key = str(name).partition(".")
        if name in blocks:
            out[name] = snapshot.array_of_entry(entry, name, "<f8", blocks[name])
        elif name in sleep:
            out[name] = snapshot.array_of_entry(entry, name, sleep[name], cap)
        elif prefix in ("method", "solver") and key.isidentifier() and len(key) <= 64:
            out[name] = snapshot.array_of_entry(entry, name, None, cap)
        else:
            raise SnapshotError(f"parts.{str(name)[:64]}", "unknown array")
    for name in (*blocks, *sleep):
        if name not in out:
            raise SnapshotError(f"parts.{name}", "is missing")
    return out


def _floats(parts):
    """The float numbers of a record's parts (a store's int block holds int64 bits, not floats)."""
    for name, value in parts.items():
        store = STORES.get(name)
        if store is not None:
            yield store.split(value)[0]
        elif value.dtype.kind == "f":
            yield value


def checksum(step, info, scene_digest, entries):
    """SHA-256 over the record's content: its step, strings and scene, every entry's name, dtype,
    shape and bytes (as written: the bytes are hashed where they lie, not copied)."""
    h = hashlib.sha256(f"{FORMAT}|{snapshot.LAYOUT_HASH}|{step}|{scene_digest}|"
                       f"{json.dumps(info, sort_keys=True, separators=(',', ':'))}|".encode())
    for name in sorted(entries):
        entry = entries[name]
        h.update(f"{name}|{entry['dtype']}|{entry['shape']}\0".encode())
        h.update(entry["data"])
    return h.hexdigest()
