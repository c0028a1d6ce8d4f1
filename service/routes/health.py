"""Liveness, readiness and the Prometheus scrape."""
from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse, PlainTextResponse

from service.errors import StrictJSONRoute
from service.schemas import ERROR_RESPONSES, Health, Readiness
from service.state import ServiceState, service_state

router = APIRouter(route_class=StrictJSONRoute, responses=ERROR_RESPONSES, tags=["health"])


@router.get("/healthz", response_model=Health, summary="the process answers")
async def healthz():
    return {"status": "ok"}


@router.get("/readyz", response_model=Readiness, responses={503: {"model": Readiness}},
            summary="ready for traffic: a model is loaded and there is room for worlds")
async def readyz(svc: ServiceState = Depends(service_state)):
    reasons = []
    if svc.learner is None:
        reasons.append(svc.learner_error or "learner unavailable")
    elif svc.learner.model_version is None:
        reasons.append("no active model")
    worlds = len(svc.worlds.entries())
    if worlds >= svc.settings.max_worlds:
        reasons.append(f"at the world limit ({svc.settings.max_worlds})")
    body = {"ready": not reasons, "model_version": svc.learner.model_version if svc.learner else None,
            "worlds": worlds, "max_worlds": svc.settings.max_worlds, "reasons": reasons}
    return JSONResponse(body, status_code=200 if not reasons else 503)


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics (text format 0.0.4)")
async def metrics(svc: ServiceState = Depends(service_state)):
    m = svc.metrics
    m.worlds.set(len(svc.worlds.entries()))
    if svc.learner is not None:
        m.buffer_cases.set(svc.learner.buffer.size())
        version = svc.learner.model_version
        m.model.replace({(version,): 1} if version is not None else {})
    if svc.jobs is not None:
        m.jobs.replace({(state,): n for state, n in svc.jobs.counts_by_state().items()})
    return PlainTextResponse(m.render(), media_type="text/plain; version=0.0.4; charset=utf-8")
