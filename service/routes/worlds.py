"""Worlds: create from a scene, inspect, step, reset, delete."""
from fastapi import APIRouter, Body, Depends, Path, Response

from engine import World
from service.errors import ApiError, StrictJSONRoute
from service.responses import json_bytes_response
from service.scene_source import scene_for_request
from service.contact_view import contact_points
from service.schemas import (ERROR_RESPONSES, CreateWorld, ErrorResponse, StepRequest, WorldDetail, WorldList,
                             WorldStepped)
from service.state import ServiceState, service_state
from service.world_store import WorldLimitReached, step_world

router = APIRouter(prefix="/v1/worlds", route_class=StrictJSONRoute, responses=ERROR_RESPONSES,
                   tags=["worlds"])

WorldId = Path(max_length=64, description="as returned by POST /v1/worlds")
NOT_FOUND = {404: {"model": ErrorResponse, "description": "no such world (deleted or expired)"}}


def _entry(svc, world_id):
    entry = svc.worlds.get(world_id)
    if entry is None:
        raise ApiError(404, f"no world {world_id!r} (deleted, expired, or never created)", field="world_id")
    return entry


def _too_many_worlds(svc):
    return ApiError(429, f"the server holds its limit of {svc.settings.max_worlds} worlds; "
                         "delete one (DELETE /v1/worlds/{id}) or wait for idle ones to expire", code="too_many_worlds")


@router.post("", status_code=201, response_model=WorldDetail, summary="create a world",
             responses={404: {"model": ErrorResponse}, 409: {"model": ErrorResponse},
                        422: {"model": ErrorResponse}, 429: {"model": ErrorResponse}})
async def create_world(request: CreateWorld, response: Response, svc: ServiceState = Depends(service_state)):
    max_bodies = svc.settings.max_bodies
    try:
        svc.worlds.check_room()  # before building a world that could not be kept (add checks again)
    except WorldLimitReached:
        raise _too_many_worlds(svc) from None

    def build():
        scene, label = scene_for_request(request.scene, request.params, request.spec, max_bodies=max_bodies)
        if request.solver == "analytic":
            return World(scene), label, None
        learner = svc.require_learner()
        if request.solver == "learned" and learner.model is None:
            raise ApiError(409, "the learned solver needs an active model, and there is none "
                                "(POST /v1/learner/train, or use solver 'hybrid')", field="solver")
        solver = learner.make_solver(request.solver, scene, label)
        return World(scene, solver=solver), label, getattr(solver, "model_version", None)

    world, label, model_version = await svc.in_worker(build)
    try:
        entry = svc.worlds.add(world, label, request.solver, model_version)
    except WorldLimitReached:
        raise _too_many_worlds(svc) from None
    response.headers["Location"] = f"/v1/worlds/{entry.world_id}"
    return entry.detail()


@router.get("", response_model=WorldList,
            summary="the live worlds (a world being stepped shows its step count as it goes)")
async def list_worlds(svc: ServiceState = Depends(service_state)):
    return {"worlds": [e.summary() for e in svc.worlds.entries()], "max_worlds": svc.settings.max_worlds}


@router.get("/{world_id}", response_model=WorldDetail, responses=NOT_FOUND, summary="a world and its state")
async def get_world(world_id: str = WorldId, svc: ServiceState = Depends(service_state)):
    entry = _entry(svc, world_id)
    async with entry.lock:
        return entry.detail()


@router.post("/{world_id}/step", response_model=WorldStepped, summary="advance a world",
             responses={**NOT_FOUND, 409: {"model": ErrorResponse, "description": "the state is not finite"},
                        422: {"model": ErrorResponse}})
async def step(world_id: str = WorldId, request: StepRequest | None = Body(None),
               svc: ServiceState = Depends(service_state)):
    request = request or StepRequest()
    steps = request.steps
    if steps > svc.settings.max_steps:
        raise ApiError(422, f"must be at most {svc.settings.max_steps} per request", field="steps",
                       code="validation_error")
    entry = _entry(svc, world_id)
    async with entry.lock:
        if not entry.world.is_finite():
            raise ApiError(409, "the world's state is no longer finite; GET it to inspect, reset or delete it",
                           code="non_finite_state")
        stats = await svc.in_worker(step_world, entry.world, steps)
        svc.metrics.record_steps(entry.solver, stats)
        out = entry.detail()
        contacts = contact_points(entry.world) if request.include_contacts else None
    # Keys in WorldStepped's order; serialised once (service/responses.py).
    out["stats"] = stats
    out["contact_points"] = contacts
    return json_bytes_response(out)


@router.post("/{world_id}/reset", response_model=WorldDetail, responses=NOT_FOUND,
             summary="back to step 0 (stepping again repeats bit for bit)")
async def reset(world_id: str = WorldId, svc: ServiceState = Depends(service_state)):
    entry = _entry(svc, world_id)
    async with entry.lock:
        await svc.in_worker(entry.world.reset)
        return entry.detail()


@router.delete("/{world_id}", status_code=204, responses=NOT_FOUND, summary="delete a world")
async def delete_world(world_id: str = WorldId, svc: ServiceState = Depends(service_state)):
    if not svc.worlds.remove(world_id):
        raise ApiError(404, f"no world {world_id!r}", field="world_id")
    return Response(status_code=204)
