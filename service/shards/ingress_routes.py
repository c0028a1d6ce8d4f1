"""The ingress's own routes: the learner's (the same router as one process's, on the sharded
learner: retraining on Ray, activation pushed to every shard), GET /v1/shards, /healthz, and
/readyz and /metrics over every shard (each shard's own, merged, with a `shard` label)."""
import json
import math
import os
from contextlib import asynccontextmanager

import anyio
import ray
from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import JSONResponse, Response

from service.errors import HANDLERS, StrictJSONRoute
from service.middleware import RequestMetricsMiddleware
from service.routes import learner
from service.schemas import ERROR_RESPONSES, Health, Readiness
from service.shards.metrics_merge import merge
from service.state import ServiceState
from service.telemetry import CONTENT_TYPE, ServiceMetrics
from service.training import TrainingJobs

router = APIRouter(route_class=StrictJSONRoute, responses=ERROR_RESPONSES, tags=["shards"])


def _ingress(request):
    return request.app.state.ingress


def _host_only(request):
    """The headers a question to the shards carries: the client's Host, which the ingress let in."""
    return [(name, value) for name, value in request.scope["headers"] if name == b"host"]


@router.get("/healthz", response_model=Health, summary="the ingress answers")
async def healthz():
    return {"status": "ok"}


@router.get("/v1/shards", summary="the shards: id, process, node, worlds, active model, the world-id prefixes served")
async def shards(request: Request):
    supervisor = _ingress(request).supervisor
    listed = sorted((h.listing() for h in supervisor.live()), key=lambda h: int(h["shard_id"][1:]))
    return {"shards": listed, "shard_count": supervisor.count, "failovers": supervisor.failovers,
            "rehomed_worlds": supervisor.rehomed_worlds,
            "ingress": {"pid": os.getpid(), "node_id": ray.get_runtime_context().get_node_id()}}


@router.get("/readyz", response_model=Readiness, responses={503: {"model": Readiness}},
            summary="ready: every shard is (a model loaded, room for worlds), all on one model version")
async def readyz(request: Request):
    supervisor = _ingress(request).supervisor
    answers = await _ingress(request).ask_all("GET", b"/readyz", _host_only(request))
    shards, reasons = [], []
    worlds = capacity = 0
    for handle, answer in sorted(answers.items(), key=lambda item: int(item[0].shard_id[1:])):
        if isinstance(answer, ConnectionError):
            reasons.append(f"shard {handle.shard_id} cannot be reached")
            continue
        body = json.loads(answer.body)
        shards.append({"shard": handle.shard_id, "ready": body["ready"], "model_version": body["model_version"],
                       "worlds": body["worlds"]})
        reasons += [f"shard {handle.shard_id}: {reason}" for reason in body["reasons"]]
        worlds += body["worlds"]
        capacity += body["max_worlds"]
    if len(shards) < supervisor.count:
        reasons.append(f"{len(shards)} of {supervisor.count} shards are serving")
    versions = {s["model_version"] for s in shards}
    if len(versions) > 1:
        reasons.append(f"the shards serve different model versions ({', '.join(sorted(map(str, versions)))})")
    body = {"ready": not reasons, "model_version": versions.pop() if len(versions) == 1 else None, "worlds": worlds,
            "max_worlds": capacity, "reasons": reasons, "shards": shards}
    return JSONResponse(body, status_code=200 if not reasons else 503)


@router.get("/metrics", summary="Prometheus metrics of every shard and the ingress, with a `shard` label")
async def metrics(request: Request):
    ingress = _ingress(request)
    svc = request.app.state.service
    answers = await ingress.ask_all("GET", b"/metrics", _host_only(request))
    texts = {h.shard_id: a.body.decode() for h, a in answers.items() if not isinstance(a, ConnectionError)}
    supervisor = ingress.supervisor
    own = svc.metrics
    own.shards.set(len(supervisor.live()))
    own.failovers.set(supervisor.failovers)
    own.forwarded.set(ingress.forwarded)
    own.shard_failures.set(ingress.shard_failures)
    try:
        cases = await svc.in_cheap_worker(svc.learner.buffer.size)
    except OSError:
        cases = math.nan
    texts["ingress"] = own.render(worlds=sum(h.worlds for h in supervisor.live()), buffer_cases=cases,
                                  model_version=svc.learner.active_version(), jobs=svc.jobs.counts_by_state()).decode()
    return Response(merge(texts), media_type=CONTENT_TYPE)


class IngressMetrics(ServiceMetrics):
    """The ingress's own series (shard="ingress" in the merged text): its routes, the shards it
    routes to, failovers and what it forwarded."""

    def __init__(self):
        super().__init__()
        from prometheus_client import Gauge

        def gauge(name, text):
            return Gauge(f"hybrid_impulse_{name}", text, registry=self.registry)

        self.shards = gauge("shards", "live shards")
        self.failovers = gauge("shard_failovers", "shards lost and their worlds moved, since the ingress started")
        self.forwarded = gauge("ingress_forwarded_requests", "requests the ingress passed to a shard")
        self.shard_failures = gauge("ingress_shard_failures", "requests cut off by a shard that stopped")


def control_app(settings, supervisor, sharded_learner, ingress):
    """The FastAPI app of the ingress's own routes."""
    metrics = IngressMetrics()

    @asynccontextmanager
    async def lifespan(app):
        jobs = TrainingJobs(sharded_learner.train, settings.max_jobs)
        app.state.service = ServiceState(
            settings=settings, metrics=metrics, worlds=None, learner=sharded_learner, learner_error=None, jobs=jobs,
            step_limiter=anyio.CapacityLimiter(1), cheap_limiter=anyio.CapacityLimiter(settings.cheap_workers),
            step_gate=None)
        app.state.ingress = ingress
        try:
            yield
        finally:
            jobs.shutdown()
            sharded_learner.close()

    app = FastAPI(title="hybrid-impulse ingress", version="0.1.0", lifespan=lifespan, exception_handlers=HANDLERS,
                  openapi_url=None, docs_url=None, redoc_url=None)  # the shards serve the API's schema
    app.include_router(router)
    app.include_router(learner.router)
    app.add_middleware(RequestMetricsMiddleware, metrics=metrics)
    return app
