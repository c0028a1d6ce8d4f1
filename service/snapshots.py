"""Snapshots over HTTP: the engine's document (engine/snapshot.py) with what the service knows of a
world besides (its scene label, solver kind and model version), and worlds built from one.

A snapshot is untrusted input: the engine checks it in full, and this module checks the
service's strings (a catalog label must name the snapshot's own scene, a model version must be
registered); every failure is a 422 naming the field under `snapshot`.
"""
import functools

from engine.catalog import build_scene, is_builtin
from engine.scene import SceneError
from engine.snapshot import SnapshotError, decode, scene_text, take, world_from
from service.errors import ApiError

KINDS = ("analytic", "learned", "hybrid")


def info_of(entry):
    """The service's strings of an entry's world: what a snapshot of it carries besides its state."""
    return {"scene": entry.scene, "solver": entry.solver, "model_version": entry.model_version}


def snapshot_of(entry):
    """The entry's world as a Snapshot, with the service's strings (whoever holds its lock)."""
    return take(entry.world, info_of(entry))


def read(doc, settings, reader=decode):
    """(Snapshot, scene label, solver kind, model version) of a document, or ApiError 422;
    `reader` makes the Snapshot (engine.snapshot.decode; a shard's kept records are
    engine.block_snapshot.read's)."""
    try:
        snap = reader(doc, max_bodies=settings.max_bodies, max_arbiters=settings.max_pairs)
    except SnapshotError as exc:
        raise _invalid(exc.field, exc.message) from None
    info = snap.info
    for key in info:
        if key not in ("scene", "solver", "model_version"):
            raise _invalid(f"world.{key}", "unknown (a snapshot's world has scene, solver and model_version)")
    kind = info.get("solver")
    if kind not in KINDS:
        raise _invalid("world.solver", f"must be one of {', '.join(KINDS)}")
    version = info.get("model_version")
    if kind == "analytic" and version is not None:
        raise _invalid("world.model_version", "must be null for an analytic world")
    return snap, _label(snap, info.get("scene")), kind, version


def build(learner, snap, label, kind, version, copies):
    """`copies` new worlds in the snapshot's state, each with its own solver like the original's."""
    def solver():
        if kind == "analytic":
            return None
        if learner is None:
            raise ApiError(503, "this snapshot's world needs the learner, which is not available",
                           code="learner_unavailable")
        try:
            return learner.solver_of_version(kind, snap.scene, label, version)
        except KeyError:
            raise _invalid("world.model_version", f"no registered model version {version!r} "
                                                  "(GET /v1/learner/models lists them)") from None
        except ValueError as exc:  # an unusable model, or one the solver refuses (a learned world needs one)
            raise _invalid("world.model_version", str(exc)) from None

    worlds = []
    for _ in range(copies):
        try:
            worlds.append(world_from(snap, solver=solver()))
        except SnapshotError as exc:  # the solver's or method's own part, which only they can check
            raise _invalid(exc.field, exc.message) from None
    return worlds


def _label(snap, label):
    """The world's scene label: a catalog name only if the snapshot's scene is that scene."""
    inline = f"inline:{snap.scene.name}"
    if label == inline:
        return label
    if not isinstance(label, str) or not is_builtin(label) or _catalog_text(label) != scene_text(snap.scene):
        raise _invalid("world.scene", f"must be {inline!r}, or the catalog name of the snapshot's own scene")
    return label


@functools.lru_cache(maxsize=64)
def _catalog_text(name):
    try:
        return scene_text(build_scene(name))
    except SceneError:
        return None


def _invalid(field, message):
    return ApiError(422, message, field=f"snapshot.{field}" if field else "snapshot", code="invalid_snapshot")
