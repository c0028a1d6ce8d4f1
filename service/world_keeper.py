"""A shard's worlds, each kept as its latest record (engine/block_snapshot.py: a snapshot packed as
the engine's blocks, a tenth of a document's cost) at the end of every request that changed it,
before the answer goes out, where another shard can read it; and a failed shard's worlds made
again from theirs (docs/DESIGN.md, shards).

The store is a FileSnapshots (service/snapshot_files.py) or anything with its put, delete and
candidates. A world whose state is no longer finite is not kept: a record holds finite numbers
only, so it would come back at its last finite step.
"""
import logging

from engine import block_snapshot
from engine.snapshot import SnapshotError
from service import snapshots
from service.admission import passes_per_step
from service.errors import ApiError

log = logging.getLogger("hybrid_impulse.service")


class WorldKeeper:
    def __init__(self, store):
        self.store = store

    def keep(self, entry):
        """Write the entry's world as it is now (whoever holds its lock)."""
        record = block_snapshot.write(entry.world, snapshots.info_of(entry))
        if record is not None:
            self.store.put(entry.world_id, record)

    def keep_all(self, entries):
        for entry in entries:
            self.keep(entry)

    def forget(self, world_id):
        self.store.delete(world_id)

    def restore(self, prefix, settings, learner):
        """[(world id, World, scene label, solver kind, model version, passes)] of every kept world
        whose id starts with `prefix`, each from its newest snapshot that decodes whole."""
        out = []
        settle = getattr(self.store, "settle", None)  # a store of several files a world says which it took
        for world_id, payloads in self.store.candidates(prefix).items():
            for index, payload in enumerate(payloads):
                try:
                    snap, label, kind, version = snapshots.read(payload, settings, block_snapshot.read)
                    world = snapshots.build(learner, snap, label, kind, version, 1)[0]
                except (ValueError, SnapshotError, ApiError) as exc:
                    log.warning("world %s: a kept snapshot does not decode (%s); trying an older one", world_id,
                                getattr(exc, "message", exc))
                    continue
                out.append((world_id, world, label, kind, version, passes_per_step(world)))
                if settle is not None:
                    settle(world_id, index)
                break
            else:
                log.error("world %s: no kept snapshot decodes; it cannot come back", world_id)
        return out
