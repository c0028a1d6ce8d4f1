"""Worlds: create from a scene or a snapshot (k copies at once), inspect, snapshot, step in slices
within budgets with actions, reset, delete (docs/DESIGN.md, the service)."""
import json
import logging
from contextlib import AsyncExitStack

from fastapi import APIRouter, Body, Path, Request, Response

from engine import World
from engine.snapshot import encode
from service import snapshots
from service.admission import candidate_pairs, over_budget, passes_per_step
from service.contact_view import contact_points
from service.errors import ApiError, StrictJSONRoute
from service.learning import FLUSH_STEPS
from service.packing import MSGPACK_CONTENT, answer, wants_msgpack
from service.scene_source import scene_for_request
from service.schemas import (ERROR_RESPONSES, CreateWorld, ErrorResponse, StepRequest, WorldDetail, WorldList,
                             WorldsCreated, WorldStepped)
from service.state import Service, service_of
from service.stepping import (check_expected_step, check_steppable, flush, flush_dropped, parse_actions, slices,
                              stepped_body)
from service.world_store import StepRun

log = logging.getLogger("hybrid_impulse.service")

UNAVAILABLE = {503: {"model": ErrorResponse, "description": "the deferral buffer cannot store cases "
                                                            "(`buffer_unavailable`); the body says how far the world got"}}

router = APIRouter(prefix="/v1/worlds", route_class=StrictJSONRoute, responses=ERROR_RESPONSES,
                   tags=["worlds"])

WorldId = Path(max_length=64, description="as returned by POST /v1/worlds")
NOT_FOUND = {404: {"model": ErrorResponse, "description": "no such world (deleted or expired)"}}


def _entry(svc, world_id):
    entry = svc.worlds.get(world_id)
    if entry is None:
        raise ApiError(404, f"no world {world_id!r} (deleted, expired, or never created)", field="world_id")
    return entry


def _admit(svc, world, field):
    """ApiError(422, over_budget) unless the world's pairs and pair-passes fit the budgets (its
    candidate pairs now, and a restored world's arbiters)."""
    s = svc.settings
    passes = passes_per_step(world)
    pairs = max(candidate_pairs(world, min(s.max_pairs, s.max_step_work // passes)), world.arbiter_count)
    reason = over_budget(pairs, passes, s.max_pairs, s.max_step_work)
    if reason is not None:
        raise ApiError(422, reason, field=field, code="over_budget")
    return passes


def _from_scene(svc, request, copies):
    """(worlds, label, solver kind, model version, passes) of a scene or spec request."""
    kind = request.solver or "hybrid"
    scene, label = scene_for_request(request.scene, request.params, request.spec, max_bodies=svc.settings.max_bodies)
    passes = _admit(svc, World(scene), "scene" if request.scene is not None else "spec")
    if kind == "analytic":
        if request.model_k is not None:
            raise ApiError(422, "`model_k` applies to the learned and hybrid solvers", field="model_k")
        return [World(scene) for _ in range(copies)], label, kind, None, passes
    learner = svc.require_learner()
    if kind == "learned" and learner.model is None:
        raise ApiError(409, "the learned solver needs an active model, and there is none "
                            "(POST /v1/learner/train, or use solver 'hybrid')", field="solver")
    model = None
    if request.model_k is not None:
        model = learner.model_for_k(scene.method, request.model_k)
        if model is None:
            raise ApiError(422, f"no registered model of method {scene.method!r} with K = {request.model_k} "
                                "(GET /v1/learner/models lists them)", field="model_k")
    try:
        worlds = [World(scene, solver=learner.make_solver(kind, scene, label, model=model)) for _ in range(copies)]
    except ValueError as exc:  # a solver that does not serve this scene's method
        raise ApiError(422, str(exc), field="solver") from None
    return worlds, label, kind, getattr(worlds[0].solver, "model_version", None), passes


def _from_snapshot(svc, request, copies):
    """(worlds, label, solver kind, model version, passes) of a snapshot request."""
    for name in ("solver", "model_k"):
        if getattr(request, name) is not None:
            raise ApiError(422, "a snapshot carries its own solver and model version", field=name)
    snap, label, kind, version = snapshots.read(request.snapshot, svc.settings)
    worlds = snapshots.build(svc.learner, snap, label, kind, version, copies)
    return worlds, label, kind, version, _admit(svc, worlds[0], "snapshot")


@router.post("", status_code=201, response_model=WorldDetail | WorldsCreated,
             summary="create a world, or `copies` of one (from a scene, a spec or a snapshot)",
             responses={404: {"model": ErrorResponse}, 409: {"model": ErrorResponse},
                        422: {"model": ErrorResponse, "description": "invalid scene or snapshot, or over a budget "
                                                                     "(`over_budget`: max_pairs, max_step_work)"},
                        429: {"model": ErrorResponse}, 200: {"content": MSGPACK_CONTENT}})
async def create_world(http: Request, svc: Service, request: CreateWorld):
    copies = request.copies or 1
    svc.worlds.check_room(copies)  # before building worlds that could not be kept (add_all checks again)
    build = _from_snapshot if request.snapshot is not None else _from_scene
    worlds, label, kind, model_version, passes = await svc.in_cheap_worker(build, svc, request, copies)
    entries = svc.worlds.add_all(worlds, label, kind, model_version, passes)
    if svc.keeper is not None:  # a shard: kept before they are acknowledged
        async with AsyncExitStack() as locks:
            for entry in entries:
                await locks.enter_async_context(entry.lock)
            await svc.keep_all(entries)
    packed = wants_msgpack(http)
    headers = {"Location": f"/v1/worlds/{entries[0].world_id}"}
    detail = entries[0].detail(packed=packed)
    if request.copies is None:
        return answer(detail, packed, 201, headers)
    return answer({"world_ids": [e.world_id for e in entries], "world": detail}, packed, 201, headers)


@router.get("", response_model=WorldList,
            summary="the live worlds (a world being stepped shows its step count as it goes)")
async def list_worlds(svc: Service):
    return {"worlds": [e.listed for e in svc.worlds.entries()], "max_worlds": svc.settings.max_worlds}


@router.get("/{world_id}", response_model=WorldDetail, responses={**NOT_FOUND, 200: {"content": MSGPACK_CONTENT}},
            summary="a world and its state")
async def get_world(http: Request, svc: Service, world_id: str = WorldId):
    entry = _entry(svc, world_id)
    async with entry.lock:
        packed = wants_msgpack(http)
        return answer(entry.detail(packed=packed), packed)


@router.get("/{world_id}/snapshot", response_model=dict,
            responses={**NOT_FOUND, 200: {"content": MSGPACK_CONTENT, "description": (
                "the snapshot document (engine/snapshot.py): JSON with its arrays as base64 text, or with "
                "`Accept: application/msgpack` the same document with raw bytes")},
                409: {"model": ErrorResponse, "description": "the state is not finite"}},
            summary="the world's complete state as a versioned, checksummed document (restore: POST /v1/worlds)")
async def get_snapshot(http: Request, svc: Service, world_id: str = WorldId):
    entry = _entry(svc, world_id)
    packed = wants_msgpack(http)
    async with entry.lock:
        def write():
            snap = snapshots.snapshot_of(entry)
            if not snap.is_finite():
                raise ApiError(409, "the world's state is no longer finite, and a snapshot holds finite numbers only; "
                                    "reset or delete it", code="non_finite_state")
            doc = encode(snap, binary=packed)
            return doc if packed else json.dumps(doc, separators=(",", ":")).encode()

        body = await svc.in_cheap_worker(write)
        entry.touch()
    if packed:
        return answer(body, True)
    return Response(body, media_type="application/json")


@router.post("/{world_id}/step", response_model=WorldStepped, summary="advance a world, with actions",
             responses={**NOT_FOUND, **UNAVAILABLE,
                        200: {"content": MSGPACK_CONTENT},
                        409: {"model": ErrorResponse, "description": "the state is not finite, the world "
                                                                    "is over its budgets (`over_budget`), or not "
                                                                    "at `expected_step` (`step_mismatch`)"},
                        422: {"model": ErrorResponse, "description": "invalid request or action "
                                                                     "(`invalid_action`: the world is untouched)"}})
async def step(http: Request, world_id: str = WorldId, request: StepRequest | None = Body(None)):
    svc = service_of(http)  # the hot route: no dependency for FastAPI to solve (service/state.py)
    request = request or StepRequest()
    s = svc.settings
    steps = request.steps
    if steps > s.max_steps:
        raise ApiError(422, f"must be at most {s.max_steps} per request", field="steps",
                       code="validation_error")
    entry = _entry(svc, world_id)
    async with entry.lock:
        world = entry.world
        check_expected_step(entry, request.expected_step)
        check_steppable(entry, s)
        run = StepRun(world, steps, passes=entry.passes, max_pairs=s.max_pairs, max_step_work=s.max_step_work,
                      max_request_work=s.max_request_work, flush_every=FLUSH_STEPS,
                      actions=parse_actions(world, request.actions))
        try:
            if entry.unflushed:
                await flush(svc, entry, run)  # the cases a failed flush kept: written first, or no step
            while not run.finished:
                await slices(svc, entry, run)
                if run.flush_due and not run.finished:
                    await flush(svc, entry, run)
                if not run.finished and await http.is_disconnected():
                    run.stopped = "client_gone"  # nobody will read the answer: free the thread
            if run.flush_due or run.stopped == "client_gone":
                await flush(svc, entry, run)
            entry.unflushed = False
        except BaseException:
            entry.refresh()  # a slice may not have published its last steps
            raise
        finally:
            entry.touch()  # idle from the end of the request, not its start
            stats = run.stats()
            if run.done:
                svc.metrics.record_steps(entry.solver, stats)
                svc.keep(entry)  # where it is now, as the answer (or the 503) says
        if svc.worlds.dropped:
            await flush_dropped(svc)
        packed = wants_msgpack(http)
        out = stepped_body(entry, run, packed, contact_points(world) if request.include_contacts else None, stats)
    # Serialised once, as FastAPI's own serialiser would (non-finite numbers as null), without
    # validating it against the response model first: tests hold its shape to the schema.
    return answer(out, packed)


@router.post("/{world_id}/reset", response_model=WorldDetail, responses={**NOT_FOUND, **UNAVAILABLE},
             summary="back to step 0 (stepping again repeats bit for bit)")
async def reset(http: Request, svc: Service, world_id: str = WorldId):
    entry = _entry(svc, world_id)
    async with entry.lock:
        if entry.unflushed:
            await flush(svc, entry, StepRun(entry.world, 0))  # the kept cases first: a failure resets nothing
        try:
            await svc.in_cheap_worker(entry.world.reset)
        finally:
            entry.touch()
            entry.refresh()
        svc.keep(entry)
        packed = wants_msgpack(http)
        return answer(entry.detail(packed=packed), packed)


@router.delete("/{world_id}", status_code=204, responses=NOT_FOUND, summary="delete a world")
async def delete_world(svc: Service, world_id: str = WorldId):
    if not svc.worlds.remove(world_id):
        raise ApiError(404, f"no world {world_id!r}", field="world_id")
    return Response(status_code=204)
