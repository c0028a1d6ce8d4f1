"""A shard's kept record (engine/block_snapshot.py) is untrusted on the way back as a snapshot
document is: a changed, cut, foreign or inconsistent record is a SnapshotError naming the field,
and a state no longer finite is not written. (That a record continues bit for bit is in
tests/test_snapshot.py, beside the documents.)"""
import hashlib

import msgpack
import numpy as np
import pytest

from engine import World, block_snapshot, load_scene
from engine.arbiters import LAYOUT
from engine.carried import SnapshotError

LIMITS = {"max_bodies": 1000, "max_arbiters": 1000}


@pytest.fixture(scope="module")
def record():
    world = World(load_scene("bomb_stack"))
    world.step(40)
    assert world.arbiter_count > 1
    return block_snapshot.write(world, {"scene": "bomb_stack", "solver": "analytic", "model_version": None})


def resealed(doc):
    """The document packed again with a fresh checksum: a check behind the checksum must catch it."""
    digest = block_snapshot.checksum(doc["step"], doc["world"], hashlib.sha256(doc["scene"].encode()).hexdigest(),
                                     doc["parts"])
    return msgpack.packb({**doc, "checksum": digest}, use_bin_type=True)


def arbiter_change(doc, field, value):
    """The document with one arbiter field's first number set to `value` (in the flat store)."""
    entry = doc["parts"]["arbiters"]
    flat = np.frombuffer(entry["data"], np.float64).copy()
    views = LAYOUT.views(flat)
    getattr(views, field).reshape(-1)[0] = value
    return {**doc, "parts": {**doc["parts"], "arbiters": {**entry, "data": flat.tobytes()}}}


def test_the_record_reads_back(record):
    snap = block_snapshot.read(record, **LIMITS)
    assert snap.step == 40 and snap.info["solver"] == "analytic" and snap.arrays["arbiters.body1"].shape[0] > 1


def test_a_state_no_longer_finite_is_not_written():
    world = World(load_scene("bomb_box"))
    world.step(3)
    world.vel[1, 0] = np.nan
    assert block_snapshot.write(world, {}) is None


@pytest.mark.parametrize("change, field", [
    (lambda raw, doc: raw[:len(raw) // 2], ""),
    (lambda raw, doc: b"\x93" + raw[1:], ""),
    (lambda raw, doc: msgpack.packb({**doc, "format": "hybrid-impulse-blocks/0"}), "format"),
    (lambda raw, doc: msgpack.packb({**doc, "layout": "0" * 16}), "layout"),
    (lambda raw, doc: msgpack.packb({**doc, "step": doc["step"] + 1}), "checksum"),
    (lambda raw, doc: msgpack.packb({**doc, "step": -1}), "step"),
    (lambda raw, doc: msgpack.packb({**doc, "step": 2 ** 63}), "step"),
    (lambda raw, doc: msgpack.packb({**doc, "step": True}), "step"),
    (lambda raw, doc: msgpack.packb({**doc, "world": {"solver": 3}}), "world.solver"),
    (lambda raw, doc: resealed({**doc, "parts": {k: v for k, v in doc["parts"].items() if k != "joints"}}),
     "parts.joints"),
    (lambda raw, doc: resealed({**doc, "parts": {**doc["parts"], "sleep.awake": doc["parts"]["joints"]}}),
     "parts.sleep.awake"),
    (lambda raw, doc: resealed({**doc, "parts": {**doc["parts"], "arbiters": {
        **doc["parts"]["arbiters"], "shape": [doc["parts"]["arbiters"]["shape"][0] - 1],
        "data": doc["parts"]["arbiters"]["data"][:-8]}}}), "arbiters"),
    (lambda raw, doc: resealed(arbiter_change(doc, "pn", np.inf)), "arbiters.pn[0]"),
    (lambda raw, doc: resealed(arbiter_change(doc, "body1", -5)), "arbiters.body1[0]"),
    (lambda raw, doc: resealed({**doc, "parts": {**doc["parts"], "bodies": {
        **doc["parts"]["bodies"], "dtype": "<i8"}}}), "bodies.dtype"),
    (lambda raw, doc: msgpack.packb({**doc, "parts": {**doc["parts"], "bodies": {
        **doc["parts"]["bodies"], "data": "AAAA"}}}), "parts.bodies.data"),
])
def test_a_bad_record_is_refused_naming_the_field(record, change, field):
    doc = msgpack.unpackb(record)
    with pytest.raises(SnapshotError) as caught:
        block_snapshot.read(change(record, doc), **LIMITS)
    assert caught.value.field == field, caught.value.message
