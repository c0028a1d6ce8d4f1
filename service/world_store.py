"""The live worlds: who they are, their limits, idle expiry, and stepping one in slices with its totals.

The store is touched only from the event loop. A world itself is touched only while its
entry's `lock` is held: the loop takes the lock, then hands the stepping to worker threads one
slice at a time, so requests for one world queue in order without tying up threads, and
requests for other worlds take turns with it. What `GET /v1/worlds` shows of a world is the
summary its last slice left (`listed`), never read from a world in mid-step.
"""
import asyncio
import math
import time
import uuid
from collections import deque
from dataclasses import dataclass, field

from engine.carried import body_rows
from engine.snapshot import state_hash
from service.errors import ApiError

# Worlds dropped (deleted or expired) whose solver may still hold cases a failed flush kept.
MAX_DROPPED = 1024
# A step's counts summed over a request, in StepStats' order; a certified world's step also
# reports the passes it ran and the arbiters it left uncertified (CERTIFIED_COUNTS).
COUNTED = ("arbiters", "contacts", "learned", "converged", "deferred")
CERTIFIED_COUNTS = ("passes", "uncertified")


@dataclass(eq=False)
class WorldEntry:
    world_id: str
    world: object  # engine.World
    scene: str  # the catalog name, or `inline:<name>` for a spec sent in the request
    solver: str  # analytic | learned | hybrid
    model_version: str | None
    passes: int = 1  # solver passes per step over each arbiter (service.admission)
    last_used: float = field(default_factory=time.monotonic)
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    listed: dict | None = None
    unflushed: bool = False  # a flush failed: the solver holds cases still to be written

    def __post_init__(self):
        self.refresh()

    def summary(self):
        """Read from the world: only by whoever holds the lock (or the worker it handed the world to)."""
        world = self.world
        return {
            "world_id": self.world_id, "scene": self.scene, "solver": self.solver,
            "model_version": self.model_version, "step": world.step_count, "time": world.time,
            "bodies": world.n_bodies, "contacts": world.contact_count, "finite": world.is_finite(),
        }

    def refresh(self):
        """Publish the summary for the list (one reference swap, so a reader sees old or new)."""
        self.listed = self.summary()

    def touch(self):
        self.last_used = time.monotonic()

    def detail(self, summary=None, hashed=None, packed=False):
        """The summary (given, or read now), the state hash (given, or taken now) and the state:
        JSON lists, or with `packed` one (bodies, 6) float64 block (service/packing.py)."""
        out = dict(summary) if summary is not None else self.summary()
        out["state_hash"] = hashed if hashed is not None else state_hash(self.world)
        if packed:
            out["state"] = packed_bodies(self.world)
            return out
        state = self.world.state()
        if not out["finite"]:
            state = {key: _nulls_for_non_finite(value) for key, value in state.items()}
        out["state"] = state
        return out


def packed_bodies(world):
    """The bodies' state as msgpack answers carry it: x, y, angle, vx, vy, angular velocity per
    body, one little-endian float64 block with its shape."""
    rows = body_rows(world)
    return {"dtype": "<f8", "shape": list(rows.shape), "data": rows.astype("<f8", copy=False).tobytes()}


def _nulls_for_non_finite(values):
    """JSON has no NaN or infinity: a blown-up world shows those entries as null."""
    if isinstance(values, list):
        return [_nulls_for_non_finite(v) for v in values]
    return values if math.isfinite(values) else None


class WorldLimitReached(ApiError):
    def __init__(self, max_worlds):
        super().__init__(429, f"the server holds its limit of {max_worlds} worlds; delete one "
                              "(DELETE /v1/worlds/{id}) or wait for idle ones to expire", code="too_many_worlds")


class WorldStore:
    def __init__(self, max_worlds, ttl_s, on_expire=None, id_prefix="", on_drop=None):
        self.max_worlds = max_worlds
        self.ttl_s = ttl_s
        self._entries = {}
        self._on_expire = on_expire  # called with the number of worlds expired
        self.id_prefix = id_prefix  # a shard names its worlds `s0-...`: the ingress routes by the prefix
        self._on_drop = on_drop  # called with each removed or expired world's id (a shard forgets its snapshot)
        self._next_sweep = 0.0
        self.dropped = deque(maxlen=MAX_DROPPED)  # solvers of removed worlds, flushed later

    def check_room(self, count=1):
        """WorldLimitReached unless `count` worlds can be added (after expiring idle ones if full)."""
        self.expire_idle(force=len(self._entries) + count > self.max_worlds)
        if len(self._entries) + count > self.max_worlds:
            raise WorldLimitReached(self.max_worlds)

    def add(self, world, scene, solver, model_version, passes=1):
        self.check_room()
        entry = WorldEntry(self.id_prefix + uuid.uuid4().hex, world, scene, solver, model_version, passes)
        self._entries[entry.world_id] = entry
        return entry

    def adopt(self, world_id, world, scene, solver, model_version, passes=1):
        """Take in a world under the id it already has (a failed shard's, from its snapshot),
        over the limit if need be: a world another shard acknowledged is never turned away."""
        entry = WorldEntry(world_id, world, scene, solver, model_version, passes)
        self._entries[world_id] = entry
        return entry

    def add_all(self, worlds, scene, solver, model_version, passes=1):
        """Add every world (one scene, solver and model) or none: WorldLimitReached if they do not all fit."""
        self.check_room(len(worlds))
        return [self.add(world, scene, solver, model_version, passes) for world in worlds]

    def get(self, world_id):
        """The entry (marked as used now), or None if there is none or it expired."""
        self.expire_idle()
        entry = self._entries.get(world_id)
        if entry is not None:
            entry.touch()
        return entry

    def remove(self, world_id):
        entry = self._entries.pop(world_id, None)
        if entry is not None:
            self._drop(entry)
        return entry is not None

    def entries(self):
        self.expire_idle()
        return list(self._entries.values())

    def expire_idle(self, force=False):
        """Delete worlds idle for longer than the TTL; sweeps at most a few times per TTL.
        A world in the middle of a request (its lock held) is never idle."""
        now = time.monotonic()
        if not force and now < self._next_sweep:
            return
        self._next_sweep = now + min(1.0, self.ttl_s / 4)
        stale = [wid for wid, e in self._entries.items()
                 if now - e.last_used > self.ttl_s and not e.lock.locked()]
        for wid in stale:
            self._drop(self._entries.pop(wid))
        if stale and self._on_expire:
            self._on_expire(len(stale))

    def _drop(self, entry):
        if self._on_drop is not None:
            self._on_drop(entry.world_id)
        if entry.unflushed:  # a failed flush left cases in its solver: written by a later request
            self.dropped.append(entry.world.solver)


# ---------------------------------------------------------------- stepping


class RequestWork:
    """The work one request may spend (`max_request_work`), shared by every world it steps."""

    def __init__(self, limit=math.inf):
        self.limit = limit
        self.spent = 0

    @property
    def exhausted(self):
        return self.spent >= self.limit


class StepRun:
    """One world's part of a step request, advanced step by step (`step_once`, or `advance` in
    slices), with its totals, its work, its actions and why it stopped.

    Work is counted as bodies plus arbiters x passes per step (the passes a certified step ran,
    else the world's fixed passes). The run stops early, with the
    state it reached, once the request's work (`budget`, a RequestWork shared by the worlds of
    one request; by default its own of `max_request_work`) is spent ("request_work") or a step
    leaves the world over its per-world budgets ("world_budget"). `actions` (engine.actions.Actions)
    are applied around its steps. A solver that buffers cases (the hybrid's `flush`) is flushed
    between steps, every `flush_every` steps, by the caller.
    """

    def __init__(self, world, steps, *, passes=1, max_pairs=math.inf, max_step_work=math.inf,
                 max_request_work=math.inf, flush_every=60, budget=None, actions=None):
        self.world = world
        self.steps = steps
        self.passes = passes
        self.max_pairs = max_pairs
        self.max_step_work = max_step_work
        self.budget = budget if budget is not None else RequestWork(max_request_work)
        self.actions = actions
        self.flush_every = flush_every
        self.flushable = hasattr(world.solver, "flush")
        self.done = 0
        self.work = 0
        self.stopped = None
        self.seconds = 0.0
        self.state_hash = None  # taken when the run ends (`end`)
        self.ended = False
        self._since_flush = 0
        self._totals = dict.fromkeys(COUNTED, 0)
        self._reasons = {}

    @property
    def finished(self):
        return self.stopped is not None or self.done >= self.steps

    @property
    def truncated(self):
        return self.done < self.steps

    @property
    def flush_due(self):
        return self.flushable and self._since_flush >= self.flush_every

    @property
    def runnable(self):
        return not self.finished and not self.flush_due

    def advance(self, seconds=math.inf):
        """Step until `seconds` have passed, a flush is due or the run ends (in a worker thread)."""
        start = time.perf_counter()
        while self.runnable:
            self.step_once()
            if time.perf_counter() - start >= seconds:
                break

    def step_once(self):
        """One step (with the actions due before it), counted and checked against the budgets."""
        start = time.perf_counter()
        world = self.world
        if self.budget.exhausted:  # spent by another world of the request
            self.stopped = "request_work"
            return
        if self.actions:
            self.actions.before_step(world, self.done == 0)
        stats = world.step()
        self._count(world, stats)
        self.done += 1
        self._since_flush += 1
        arbiters = world.arbiter_count
        passes = stats.get("passes", self.passes) if stats else self.passes
        work = world.n_bodies + arbiters * passes
        self.work += work
        self.budget.spent += work
        if arbiters > self.max_pairs or arbiters * passes > self.max_step_work:
            self.stopped = "world_budget"
        elif self.budget.exhausted and self.done < self.steps:
            self.stopped = "request_work"
        self.seconds += time.perf_counter() - start

    def end(self):
        """Note the state hash the answer carries (in the worker, once the run has finished)."""
        self.state_hash = state_hash(self.world)
        self.ended = True

    def flush(self):
        """Write the solver's pending cases (OSError, e.g. BufferUnavailable, keeps them pending)."""
        if not self.flushable:
            return
        start = time.perf_counter()
        try:
            self.world.solver.flush()
        finally:
            self.seconds += time.perf_counter() - start
        self._since_flush = 0

    def _count(self, world, stats):
        if not stats:  # the plain analytic solver reports nothing: count what it solved
            # (from the one-call step's flat store: world.arbiters would build its views every step)
            stats = {"arbiters": world.arbiter_count, "contacts": world.contact_count}
        for key in COUNTED:
            self._totals[key] += stats.get(key, 0)
        for key in CERTIFIED_COUNTS:
            if key in stats:
                self._totals[key] = self._totals.get(key, 0) + stats[key]
        for reason, n in stats.get("deferral_reasons", {}).items():
            self._reasons[reason] = self._reasons.get(reason, 0) + n

    def stats(self):
        """The request's totals (StepStats)."""
        reasons = dict(self._reasons)
        unexplained = self._totals["deferred"] - sum(reasons.values())
        if unexplained > 0:
            reasons["unspecified"] = unexplained
        return {"steps": self.done, **self._totals, "deferral_reasons": reasons,
                "elapsed_ms": self.seconds * 1e3, "work": self.work,
                **{key: self._totals.get(key) for key in CERTIFIED_COUNTS}}
