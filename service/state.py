"""What the routes share: settings, metrics, the worlds, the learner, the training jobs, and the
three thread pools (docs/DESIGN.md, the service); built by the app's lifespan, handed to each
route through the `service_state` dependency."""
import threading
from dataclasses import dataclass, field
from typing import Annotated

import anyio
from fastapi import Depends, Request

from service.errors import ApiError

# Writers that may wait on the buffer's commit at once (they share one group commit).
BUFFER_WRITERS = 8


@dataclass
class ServiceState:
    settings: object
    metrics: object
    worlds: object  # WorldStore
    learner: object  # Learner, or None when it is unavailable
    learner_error: str | None  # why the learner is unavailable
    jobs: object  # TrainingJobs, or None without a learner
    step_limiter: anyio.CapacityLimiter  # threads for slices: step_workers + BUFFER_WRITERS
    cheap_limiter: anyio.CapacityLimiter
    step_gate: threading.BoundedSemaphore  # step_workers: the threads stepping at once
    buffer_limiter: anyio.CapacityLimiter = field(default_factory=lambda: anyio.CapacityLimiter(BUFFER_WRITERS))
    shard_id: str | None = None  # a shard's name (`serve --shards`); None: the single process
    keeper: object = None  # a shard's WorldKeeper (service/world_keeper.py); None: worlds are not kept

    def keep(self, entry):
        """A shard keeps the entry's world where another shard can read it, at the end of a request
        that changed it (whoever holds its lock); the single process keeps nothing."""
        if self.keeper is not None:
            self.keeper.keep(entry)

    async def keep_all(self, entries):
        """`keep` for many worlds (copies, a batch), on a cheap thread."""
        if self.keeper is not None and entries:
            await self.in_cheap_worker(self.keeper.keep_all, entries)

    # Not cancellable once started: a client that hangs up cannot leave a world half-stepped
    # while its lock is released.

    async def in_step_worker(self, fn, *args):
        """Blocking stepping work, off the event loop."""
        return await anyio.to_thread.run_sync(fn, *args, limiter=self.step_limiter)

    async def in_cheap_worker(self, fn, *args):
        """Short blocking work (scene building, model loading, registry reads), never queued behind steps."""
        return await anyio.to_thread.run_sync(fn, *args, limiter=self.cheap_limiter)

    async def in_buffer_writer(self, fn, *args):
        """A deferral-buffer commit (an fsync), off the stepping threads."""
        return await anyio.to_thread.run_sync(fn, *args, limiter=self.buffer_limiter)

    def require_learner(self):
        if self.learner is None:
            raise ApiError(503, self.learner_error or "the learner is not available", code="learner_unavailable")
        return self.learner


def service_of(request: Request) -> ServiceState:
    """The app's ServiceState, read straight from the request: the step routes do, since FastAPI's
    solving of the `Service` dependency was a tenth of a small step request's time."""
    return request.app.state.service


async def service_state(request: Request) -> ServiceState:
    return service_of(request)


# A route's parameter `svc: Service` receives the app's ServiceState.
Service = Annotated[ServiceState, Depends(service_state)]
