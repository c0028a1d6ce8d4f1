"""The learner: retraining jobs, model versions (promote or roll back), the deferral buffer.

The mutating routes (train, activate) need `Authorization: Bearer <token>` when the server was
started with HYBRID_IMPULSE_LEARNER_TOKEN set.
"""
import hmac

from fastapi import APIRouter, Body, Depends, Path, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.errors import ApiError, StrictJSONRoute
from service.learning import ModelUnusable
from service.schemas import (ERROR_RESPONSES, Activated, BufferSummary, ErrorResponse, Job, JobList, ModelList,
                             TrainAccepted, TrainRequest)
from service.state import Service

router = APIRouter(prefix="/v1/learner", route_class=StrictJSONRoute, responses=ERROR_RESPONSES,
                   tags=["learner"])

_bearer = HTTPBearer(auto_error=False, description="needed when HYBRID_IMPULSE_LEARNER_TOKEN is set")
UNAUTHORIZED = {401: {"model": ErrorResponse, "description": "missing or wrong token"}}


async def require_token(svc: Service, credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)):
    expected = svc.settings.learner_token
    if expected is None:
        return
    given = credentials.credentials if credentials is not None else ""
    if not hmac.compare_digest(given.encode(), expected.encode()):
        raise ApiError(401, "this route needs `Authorization: Bearer <token>` with the server's learner token",
                       field="authorization", headers={"WWW-Authenticate": "Bearer"})


@router.post("/train", status_code=202, response_model=TrainAccepted, dependencies=[Depends(require_token)],
             summary="retrain on the buffer in the background",
             responses={**UNAUTHORIZED, 409: {"model": ErrorResponse, "description": "a job is already running"}})
async def train(svc: Service, response: Response, request: TrainRequest | None = Body(None)):
    svc.require_learner()
    job = svc.jobs.submit((request or TrainRequest()).seed)  # JobAlreadyRunning: 409
    url = f"/v1/learner/jobs/{job.job_id}"
    response.headers["Location"] = url
    return {"job_id": job.job_id, "status_url": url}


@router.get("/jobs", response_model=JobList, summary="training jobs since the server started")
async def list_jobs(svc: Service):
    svc.require_learner()
    return {"jobs": svc.jobs.jobs()}


@router.get("/jobs/{job_id}", response_model=Job, responses={404: {"model": ErrorResponse}},
            summary="a training job's state, metrics and resulting model version")
async def get_job(svc: Service, job_id: str = Path(max_length=64)):
    svc.require_learner()
    job = svc.jobs.get(job_id)
    if job is None:
        raise ApiError(404, f"no training job {job_id!r}", field="job_id")
    return job


@router.get("/models", response_model=ModelList, summary="the registered model versions and the active one")
async def list_models(svc: Service):
    learner = svc.require_learner()
    versions, active = await svc.in_cheap_worker(learner.versions)
    return {"active": active, "versions": versions}


@router.post("/models/{version}/activate", response_model=Activated, dependencies=[Depends(require_token)],
             summary="make a version active (promote or roll back); new worlds use it",
             responses={**UNAUTHORIZED, 404: {"model": ErrorResponse},
                        409: {"model": ErrorResponse, "description": "the version's files cannot be loaded "
                                                                    "(`unusable_model`); the active one stays"}})
async def activate(svc: Service, version: str = Path(max_length=128)):
    learner = svc.require_learner()
    try:
        active = await svc.in_cheap_worker(learner.activate, version)
    except KeyError:
        raise ApiError(404, f"no model version {version!r} (GET /v1/learner/models lists them)",
                       field="version") from None
    except ModelUnusable as exc:
        raise ApiError(409, str(exc), field="version", code="unusable_model") from None
    return {"active": active}


@router.get("/buffer", response_model=BufferSummary, summary="the deferred cases collected for retraining",
            responses={503: {"model": ErrorResponse, "description": "the buffer cannot be read "
                                                                    "(`buffer_unavailable`)"}})
async def buffer(svc: Service):
    learner = svc.require_learner()
    try:
        return await svc.in_cheap_worker(learner.buffer_summary)
    except OSError as exc:  # learner.buffer.BufferUnavailable
        raise ApiError(503, str(exc), code="buffer_unavailable") from None
