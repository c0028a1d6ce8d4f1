"""The live worlds: who they are, their limits, idle expiry, and stepping one with its totals.

The store is touched only from the event loop. A world itself is touched only while its
entry's `lock` is held: the loop takes the lock, then hands the stepping to a worker thread,
so requests for one world queue in order without tying up threads, and requests for other
worlds go on.
"""
import asyncio
import math
import time
import uuid
from dataclasses import dataclass, field



@dataclass(eq=False)
class WorldEntry:
    world_id: str
    world: object  # engine.World
    scene: str  # the catalog name, or `inline:<name>` for a spec sent in the request
    solver: str  # analytic | learned | hybrid
    model_version: str | None
    last_used: float = field(default_factory=time.monotonic)
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)

    def summary(self):
        world = self.world
        return {
            "world_id": self.world_id, "scene": self.scene, "solver": self.solver,
            "model_version": self.model_version, "step": world.step_count, "time": world.time,
            "bodies": world.n_bodies, "contacts": world.contact_count, "finite": world.is_finite(),
        }

    def detail(self):
        out = self.summary()
        state = self.world.state()
        if not out["finite"]:
            state = {key: _nulls_for_non_finite(value) for key, value in state.items()}
        out["state"] = state
        return out


def _nulls_for_non_finite(values):
    """JSON has no NaN or infinity: a blown-up world shows those entries as null."""
    if isinstance(values, list):
        return [_nulls_for_non_finite(v) for v in values]
    return values if math.isfinite(values) else None


class WorldLimitReached(Exception):
    pass


class WorldStore:
    def __init__(self, max_worlds, ttl_s, on_expire=None):
        self.max_worlds = max_worlds
        self.ttl_s = ttl_s
        self._entries = {}
        self._on_expire = on_expire  # called with the number of worlds expired
        self._next_sweep = 0.0

    def __len__(self):
        return len(self._entries)

    def check_room(self):
        """WorldLimitReached unless a world can be added (after expiring idle ones if full)."""
        self.expire_idle(force=len(self._entries) >= self.max_worlds)
        if len(self._entries) >= self.max_worlds:
            raise WorldLimitReached(self.max_worlds)

    def add(self, world, scene, solver, model_version):
        self.check_room()
        entry = WorldEntry(uuid.uuid4().hex, world, scene, solver, model_version)
        self._entries[entry.world_id] = entry
        return entry

    def get(self, world_id):
        """The entry (marked as used now), or None if there is none or it expired."""
        self.expire_idle()
        entry = self._entries.get(world_id)
        if entry is not None:
            entry.last_used = time.monotonic()
        return entry

    def remove(self, world_id):
        return self._entries.pop(world_id, None) is not None

    def entries(self):
        self.expire_idle()
        return list(self._entries.values())

    def expire_idle(self, force=False):
        """Delete worlds idle for longer than the TTL; sweeps at most a few times per TTL."""
        now = time.monotonic()
        if not force and now < self._next_sweep:
            return 0
        self._next_sweep = now + min(1.0, self.ttl_s / 4)
        stale = [wid for wid, e in self._entries.items()
                 if now - e.last_used > self.ttl_s and not e.lock.locked()]
        for wid in stale:
            del self._entries[wid]
        if stale and self._on_expire:
            self._on_expire(len(stale))
        return len(stale)


def step_world(world, steps):
    """Advance `steps` steps; the per-request totals of the solver's statistics (StepStats).

    A solver that batches its buffer writes (the hybrid's `flush`) writes the rest here.
    """
    arbiters = contacts = learned = deferred = 0
    reasons = {}
    start = time.perf_counter()
    for _ in range(steps):
        stats = world.step()
        if not stats:  # the plain analytic solver reports nothing: count what it solved
            # arbiter_count / contact_count read the one-call step's flat store; going through
            # world.arbiters would build its namedtuple of views every step.
            arbiters += world.arbiter_count
            contacts += world.contact_count
            continue
        arbiters += stats.get("arbiters", 0)
        contacts += stats.get("contacts", 0)
        learned += stats.get("learned", 0)
        deferred += stats.get("deferred", 0)
        for reason, n in stats.get("deferral_reasons", {}).items():
            reasons[reason] = reasons.get(reason, 0) + n
    flush = getattr(world.solver, "flush", None)
    if flush is not None:
        flush()  # the deferred cases are durable before the request is answered
    elapsed_ms = (time.perf_counter() - start) * 1e3
    unexplained = deferred - sum(reasons.values())
    if unexplained > 0:
        reasons["unspecified"] = unexplained
    return {"steps": steps, "arbiters": arbiters, "contacts": contacts, "learned": learned,
            "deferred": deferred, "deferral_reasons": reasons, "elapsed_ms": elapsed_ms}
