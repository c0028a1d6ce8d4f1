"""Liveness, readiness and the Prometheus scrape."""
import math

from fastapi import APIRouter
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from service.errors import StrictJSONRoute
from service.schemas import ERROR_RESPONSES, Health, Readiness
from service.state import Service
from service.telemetry import CONTENT_TYPE

router = APIRouter(route_class=StrictJSONRoute, responses=ERROR_RESPONSES, tags=["health"])


@router.get("/healthz", response_model=Health, summary="the process answers")
async def healthz():
    return {"status": "ok"}


@router.get("/readyz", response_model=Readiness, responses={503: {"model": Readiness}},
            summary="ready for traffic: a model is loaded and there is room for worlds")
async def readyz(svc: Service):
    reasons = []
    if svc.learner is None:
        reasons.append(svc.learner_error or "learner unavailable")
    elif svc.learner.model_version is None:
        reasons.append(svc.learner.model_error or "no active model")
    worlds = len(svc.worlds.entries())
    if worlds >= svc.settings.max_worlds:
        reasons.append(f"at the world limit ({svc.settings.max_worlds})")
    body = {"ready": not reasons, "model_version": svc.learner.model_version if svc.learner else None,
            "worlds": worlds, "max_worlds": svc.settings.max_worlds, "reasons": reasons}
    if svc.shard_id is not None:
        body["shard"] = svc.shard_id
    return JSONResponse(body, status_code=200 if not reasons else 503)


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics (text format 0.0.4)")
async def metrics(svc: Service):
    learner = svc.learner
    # The buffer's count waits for its commit lock: on a cheap thread, never on the event loop.
    try:
        cases = await svc.in_cheap_worker(learner.buffer.size) if learner is not None else None
    except OSError:  # learner.buffer.BufferUnavailable: the scrape still answers, the count unknown
        cases = math.nan
    budget = learner.buffer_budget() if learner is not None else None
    text = svc.metrics.render(worlds=len(svc.worlds.entries()), buffer_cases=cases, buffer_budget=budget,
                              model_version=learner.model_version if learner is not None else None,
                              jobs=svc.jobs.counts_by_state() if svc.jobs is not None else None)
    return Response(text, media_type=CONTENT_TYPE)
