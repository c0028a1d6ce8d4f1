"""Worlds: create from a scene, inspect, step in slices within budgets, reset, delete
(docs/DESIGN.md, the service)."""
import logging

from fastapi import APIRouter, Body, Path, Request, Response
from pydantic_core import to_json

from engine import World
from service.admission import candidate_pairs, over_budget, passes_per_step
from service.contact_view import contact_points
from service.errors import ApiError, StrictJSONRoute
from service.learning import FLUSH_STEPS
from service.scene_source import scene_for_request
from service.schemas import (ERROR_RESPONSES, CreateWorld, ErrorResponse, StepRequest, WorldDetail, WorldList,
                             WorldStepped)
from service.state import Service
from service.world_store import StepRun

log = logging.getLogger("hybrid_impulse.service")

# Seconds of stepping a request gets on a stepping thread before it queues again behind the others.
SLICE_S = 0.02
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
    """ApiError(422, over_budget) unless the world's pairs and pair-passes fit the budgets."""
    s = svc.settings
    passes = passes_per_step(world)
    pairs = candidate_pairs(world, min(s.max_pairs, s.max_step_work // passes))
    reason = over_budget(pairs, passes, s.max_pairs, s.max_step_work)
    if reason is not None:
        raise ApiError(422, reason, field=field, code="over_budget")
    return passes


@router.post("", status_code=201, response_model=WorldDetail, summary="create a world",
             responses={404: {"model": ErrorResponse}, 409: {"model": ErrorResponse},
                        422: {"model": ErrorResponse, "description": "invalid scene, or over a budget "
                                                                     "(`over_budget`: max_pairs, max_step_work)"},
                        429: {"model": ErrorResponse}})
async def create_world(svc: Service, request: CreateWorld, response: Response):
    max_bodies = svc.settings.max_bodies
    svc.worlds.check_room()  # before building a world that could not be kept (add checks again)

    def build():
        scene, label = scene_for_request(request.scene, request.params, request.spec, max_bodies=max_bodies)
        passes = _admit(svc, World(scene), "scene" if request.scene is not None else "spec")
        if request.solver == "analytic":
            if request.model_k is not None:
                raise ApiError(422, "`model_k` applies to the learned and hybrid solvers", field="model_k")
            return World(scene), label, None, passes
        learner = svc.require_learner()
        if request.solver == "learned" and learner.model is None:
            raise ApiError(409, "the learned solver needs an active model, and there is none "
                                "(POST /v1/learner/train, or use solver 'hybrid')", field="solver")
        model = None
        if request.model_k is not None:
            model = learner.model_for_k(scene.method, request.model_k)
            if model is None:
                raise ApiError(422, f"no registered model of method {scene.method!r} with K = {request.model_k} "
                                    "(GET /v1/learner/models lists them)", field="model_k")
        solver = learner.make_solver(request.solver, scene, label, model=model)
        return World(scene, solver=solver), label, getattr(solver, "model_version", None), passes

    world, label, model_version, passes = await svc.in_cheap_worker(build)
    entry = svc.worlds.add(world, label, request.solver, model_version, passes)
    response.headers["Location"] = f"/v1/worlds/{entry.world_id}"
    return entry.detail()


@router.get("", response_model=WorldList,
            summary="the live worlds (a world being stepped shows its step count as it goes)")
async def list_worlds(svc: Service):
    return {"worlds": [e.listed for e in svc.worlds.entries()], "max_worlds": svc.settings.max_worlds}


@router.get("/{world_id}", response_model=WorldDetail, responses=NOT_FOUND, summary="a world and its state")
async def get_world(svc: Service, world_id: str = WorldId):
    entry = _entry(svc, world_id)
    async with entry.lock:
        return entry.detail()


def _buffer_unavailable(entry, run, exc):
    step = entry.world.step_count
    done = run.done if run is not None else 0
    log.warning("deferral buffer unavailable (world %s at step %d): %s", entry.world_id, step, exc)
    return ApiError(503, f"the deferral buffer cannot store this world's deferred cases ({exc}); the world "
                         f"advanced {done} steps of this request and is at step {step}; its cases are kept "
                         "in memory and written by its next request", code="buffer_unavailable",
                    extra={"world_id": entry.world_id, "step": step, "steps_done": done})


def _slice(run, entry, gate):
    """One slice of a request on a stepping thread, within the gate; the list then shows the step
    it reached. A run that ends here writes its last cases on this thread, past the gate."""
    with gate:
        run.advance(SLICE_S)
        entry.refresh()
    if run.finished:
        run.flush()


async def _writing(entry, run, in_thread, fn, *args):
    """`in_thread(fn, *args)`, which may write the buffer; a failed write keeps the cases and answers 503."""
    try:
        await in_thread(fn, *args)
    except OSError as exc:  # learner.buffer.BufferUnavailable is an OSError
        entry.unflushed = True
        raise _buffer_unavailable(entry, run, exc) from None


async def _flush(svc, entry, run):
    if run.flushable:
        await _writing(entry, run, svc.in_buffer_writer, run.flush)
        entry.unflushed = False


async def _flush_dropped(svc):
    """Write what removed worlds' solvers still hold; once one fails, it and the rest wait for the next time."""
    dropped = svc.worlds.dropped
    while dropped:
        solver = dropped.popleft()
        try:
            await svc.in_buffer_writer(solver.flush)
        except OSError:
            dropped.appendleft(solver)
            return


@router.post("/{world_id}/step", response_model=WorldStepped, summary="advance a world",
             responses={**NOT_FOUND, **UNAVAILABLE,
                        409: {"model": ErrorResponse, "description": "the state is not finite, or the world "
                                                                    "is over its budgets (`over_budget`)"},
                        422: {"model": ErrorResponse}})
async def step(http: Request, svc: Service, world_id: str = WorldId, request: StepRequest | None = Body(None)):
    request = request or StepRequest()
    s = svc.settings
    steps = request.steps
    if steps > s.max_steps:
        raise ApiError(422, f"must be at most {s.max_steps} per request", field="steps",
                       code="validation_error")
    entry = _entry(svc, world_id)
    async with entry.lock:
        world = entry.world
        if not world.is_finite():
            raise ApiError(409, "the world's state is no longer finite; GET it to inspect, reset or delete it",
                           code="non_finite_state")
        reason = over_budget(world.arbiter_count, entry.passes, s.max_pairs, s.max_step_work)
        if reason is not None:
            raise ApiError(409, f"the world is over its budget: {reason}; reset or delete it", code="over_budget")
        run = StepRun(world, steps, passes=entry.passes, max_pairs=s.max_pairs, max_step_work=s.max_step_work,
                      max_request_work=s.max_request_work, flush_every=FLUSH_STEPS)
        try:
            if entry.unflushed:
                await _flush(svc, entry, run)  # the cases a failed flush kept: written first, or no step
            while not run.finished:
                await _writing(entry, run, svc.in_step_worker, _slice, run, entry, svc.step_gate)
                if run.flush_due and not run.finished:
                    await _flush(svc, entry, run)
                if not run.finished and await http.is_disconnected():
                    run.stopped = "client_gone"  # nobody will read the answer: free the thread
            if run.flush_due or run.stopped == "client_gone":
                await _flush(svc, entry, run)
            entry.unflushed = False
        except BaseException:
            entry.refresh()  # a slice may not have published its last steps
            raise
        finally:
            entry.touch()  # idle from the end of the request, not its start
            stats = run.stats()
            if run.done:
                svc.metrics.record_steps(entry.solver, stats)
        if svc.worlds.dropped:
            await _flush_dropped(svc)
        out = entry.detail(entry.listed)  # the summary the last slice published, after its last step
        contacts = contact_points(world) if request.include_contacts else None
    # Keys in WorldStepped's order. Serialised once, as FastAPI's own serialiser would (non-finite numbers
    # as null), without validating it against the response model first: tests hold its shape to the schema.
    out["stats"] = stats
    out["contact_points"] = contacts
    out["truncated"] = run.truncated
    out["truncated_reason"] = run.stopped if run.truncated else None
    return Response(to_json(out, inf_nan_mode="null"), media_type="application/json")


@router.post("/{world_id}/reset", response_model=WorldDetail, responses={**NOT_FOUND, **UNAVAILABLE},
             summary="back to step 0 (stepping again repeats bit for bit)")
async def reset(svc: Service, world_id: str = WorldId):
    entry = _entry(svc, world_id)
    async with entry.lock:
        if entry.unflushed:
            await _flush(svc, entry, StepRun(entry.world, 0))  # the kept cases first: a failure resets nothing
        try:
            await svc.in_cheap_worker(entry.world.reset)
        finally:
            entry.touch()
            entry.refresh()
        return entry.detail()


@router.delete("/{world_id}", status_code=204, responses=NOT_FOUND, summary="delete a world")
async def delete_world(svc: Service, world_id: str = WorldId):
    if not svc.worlds.remove(world_id):
        raise ApiError(404, f"no world {world_id!r}", field="world_id")
    return Response(status_code=204)
