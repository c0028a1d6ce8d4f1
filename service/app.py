"""The FastAPI app: `create_app(settings)` wires settings, the learner, the routes and the error handlers.

    uvicorn's view:  RequestMetrics -> BodyLimit -> RequestGuard -> FastAPI (errors -> routes -> engine / learner)

The lifespan opens the learner on the data directory (installing the shipped model on a first
start), and closes the buffer on the way out. `GET /` is left for the browser viewer.
"""
import logging
import threading
from contextlib import asynccontextmanager

import anyio
from fastapi import FastAPI

from service import learning
from service.errors import HANDLERS
from service.middleware import BodyLimitMiddleware, RequestGuardMiddleware, RequestMetricsMiddleware
from service.routes import batch, health, learner, scenes, viewer, worlds
from service.settings import Settings
from service.state import BUFFER_WRITERS, ServiceState
from service.telemetry import ServiceMetrics
from service.threads import set_torch_threads
from service.training import TrainingJobs
from service.world_store import WorldStore

log = logging.getLogger("hybrid_impulse.service")


HOT_PATHS = ("/v1/worlds/{world_id}/step", "/v1/batch/step")


def create_app(settings=None, *, open_learner=learning.open_learner, shard_id=None, keeper=None):
    """The app. `open_learner(settings)` returns a `learning.Learner` (tests pass their own). A
    shard (service/shards/) names its worlds `<shard_id>-...` and keeps each in `keeper`."""
    settings = settings or Settings.from_env()
    metrics = ServiceMetrics()

    @asynccontextmanager
    async def lifespan(app):
        set_torch_threads(settings.torch_threads)
        try:
            learner_handle = await anyio.to_thread.run_sync(open_learner, settings)
            learner_error = None
        except learning.LearnerUnavailable as exc:
            log.warning("serving analytic worlds only: %s", exc)
            learner_handle, learner_error = None, str(exc)
        jobs = TrainingJobs(learner_handle.train, settings.max_jobs) if learner_handle is not None else None
        app.state.service = ServiceState(
            settings=settings, metrics=metrics,
            worlds=WorldStore(settings.max_worlds, settings.world_ttl_s, on_expire=metrics.worlds_expired.inc,
                              id_prefix=f"{shard_id}-" if shard_id else "",
                              on_drop=keeper.forget if keeper is not None else None),
            learner=learner_handle, learner_error=learner_error, jobs=jobs,
            step_limiter=anyio.CapacityLimiter(settings.step_workers + BUFFER_WRITERS),
            cheap_limiter=anyio.CapacityLimiter(settings.cheap_workers),
            step_gate=threading.BoundedSemaphore(settings.step_workers),
            shard_id=shard_id, keeper=keeper,
        )
        try:
            yield
        finally:
            if jobs is not None:
                jobs.shutdown()
            if learner_handle is not None:
                learner_handle.close()

    app = FastAPI(
        title="hybrid-impulse",
        version="0.1.0",
        summary="2D rigid-body worlds stepped by a learned contact solver that defers to Box2D-Lite",
        lifespan=lifespan,
        exception_handlers=HANDLERS,
    )
    # The routes join the app's own router (their paths and tags are already whole): an included
    # router (FastAPI's _IncludedRouter) matches every request twice over its routes.
    for module in (health, scenes, worlds, batch, learner, viewer):
        app.router.routes.extend(module.router.routes)
    # The router tries its routes in order: the step routes, most of the traffic, first (the 13
    # routes it tried before the single step cost about 8 % of a small step request).
    app.router.routes.sort(key=lambda route: getattr(route, "path", None) not in HOT_PATHS)
    # Added last runs first: metrics see every request, 413s and refused hosts included.
    app.add_middleware(RequestGuardMiddleware, allowed_hosts=settings.allowed_hosts)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes, drain_bytes=settings.max_drain_bytes)
    app.add_middleware(RequestMetricsMiddleware, metrics=metrics)
    return app
