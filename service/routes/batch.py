"""Batch steps: many worlds advanced by one request, each item answered as its own step request
would have been, one item's error failing no other (docs/DESIGN.md, batch steps).

A batch is one request: its worlds share the request's work budget (max_request_work) and step
in lockstep through one group (service/group_run.py), in slices that take turns with every
other request's, under each world's lock (taken in world-id order, so two batches never wait on
each other). Items that cannot step (no such world, a world named twice, too many steps, a bad
action, a world not at its `expected_step`, not finite or over its budgets) are answered with the error a single request
would get, naming the item's field (`items[3].actions[0].body`), and change nothing.
"""
import asyncio
from contextlib import AsyncExitStack, nullcontext

from fastapi import APIRouter, Request

from service.errors import ApiError, StrictJSONRoute, error_content
from service.group_run import GroupRun
from service.learning import FLUSH_STEPS
from service.packing import MSGPACK_CONTENT, answer, wants_msgpack
from service.schemas import ERROR_RESPONSES, BatchRequest, BatchStepped, ErrorResponse
from service.state import service_of
from service.stepping import (INLINE_S, check_expected_step, check_steppable, flush, flush_dropped, group_slice,
                              parse_actions, runs_inline, stepped_body)
from service.world_store import RequestWork, StepRun

router = APIRouter(prefix="/v1/batch", route_class=StrictJSONRoute, responses=ERROR_RESPONSES, tags=["batch"])


def _failed(world_id, exc):
    """A batch result for an item answered with `exc` (an ApiError), as its single request would be."""
    detail = f"{exc.field}: {exc.message}" if exc.field else exc.message
    error = error_content(exc.code, detail, exc.field, [{"field": exc.field, "message": exc.message, "type": exc.code}],
                          exc.extra)
    return {"world_id": world_id, "status": exc.status, "result": None, "error": error}


@router.post("/step", response_model=BatchStepped, summary="advance many worlds in one request",
             responses={200: {"content": MSGPACK_CONTENT},
                        422: {"model": ErrorResponse, "description": "invalid request, or more items than the "
                                                                     "server's max_batch_items"}})
async def batch_step(http: Request, request: BatchRequest):
    svc = service_of(http)  # a hot route: no dependency for FastAPI to solve (service/state.py)
    s = svc.settings
    items = request.items
    if len(items) > s.max_batch_items:
        raise ApiError(422, f"{len(items)} items; this server steps at most {s.max_batch_items} worlds per batch "
                            "(max_batch_items: --max-batch-items, HYBRID_IMPULSE_MAX_BATCH_ITEMS)", field="items")
    results = [None] * len(items)
    entries, first = {}, {}
    for i, item in enumerate(items):
        if item.steps > s.max_steps:
            results[i] = _failed(item.world_id, ApiError(422, f"must be at most {s.max_steps} per request",
                                                         field=f"items[{i}].steps"))
        elif item.world_id in first:
            results[i] = _failed(item.world_id, ApiError(422, f"names the world of items[{first[item.world_id]}]; "
                                                              "give each world once", field=f"items[{i}].world_id"))
        elif (entry := svc.worlds.get(item.world_id)) is None:
            results[i] = _failed(item.world_id, ApiError(404, f"no world {item.world_id!r} (deleted, expired, or "
                                                              "never created)", field=f"items[{i}].world_id"))
        else:
            first[item.world_id] = i
            entries[i] = entry
    async with AsyncExitStack() as locks:
        for _, entry in sorted(entries.items(), key=lambda pair: pair[1].world_id):
            await locks.enter_async_context(entry.lock)
        try:
            runs, stats = await _run(http, svc, items, entries, results)
        finally:
            for entry in entries.values():
                entry.touch()  # idle from the end of the request, not its start
        await svc.keep_all([entries[i] for i, run in runs.items() if run.done])  # a shard's, before the answer
        packed = wants_msgpack(http)
        for i, run in runs.items():
            if results[i] is None:
                results[i] = {"world_id": items[i].world_id, "status": 200,
                              "result": stepped_body(entries[i], run, packed, stats=stats[i]), "error": None}
    if svc.worlds.dropped:
        await flush_dropped(svc)
    body = {"results": results, "elapsed_ms": sum(run.seconds for run in runs.values()) * 1e3,
            "work": sum(run.work for run in runs.values())}
    return answer(body, packed)


async def _run(http, svc, items, entries, results):
    """Check, then step the items' worlds as one group; ({item index: StepRun}, {item index: its
    stats}) of those stepped (an item that failed on the way has its error in `results`)."""
    s = svc.settings
    budget = RequestWork(s.max_request_work)
    runs = {}
    for i, entry in entries.items():
        try:
            check_expected_step(entry, items[i].expected_step, f"items[{i}].expected_step")
            check_steppable(entry, s)
            actions = parse_actions(entry.world, items[i].actions, f"items[{i}].actions")
        except ApiError as exc:
            results[i] = _failed(items[i].world_id, exc)
            continue
        runs[i] = StepRun(entry.world, items[i].steps, passes=entry.passes, max_pairs=s.max_pairs,
                          max_step_work=s.max_step_work, budget=budget, flush_every=FLUSH_STEPS, actions=actions)

    async def write(i):
        """Flush item i's cases; a failure answers that item 503 and stops its world where it is."""
        try:
            await flush(svc, entries[i], runs[i])
        except ApiError as exc:
            results[i] = _failed(items[i].world_id, exc)
            runs[i].stopped = "buffer_unavailable"

    for i in list(runs):
        if entries[i].unflushed:
            await write(i)  # the cases a failed flush kept: written first, or no step
    order = [i for i in runs if results[i] is None]
    group = GroupRun([runs[i] for i in order])
    stepped = [entries[i] for i in order]
    inline = runs_inline(group.runs, stepped)  # a small batch's first slice on the event loop
    try:
        while not group.finished:
            if inline:
                inline = False
                ending = group_slice(group, stepped, nullcontext(), INLINE_S)
            else:
                ending = await svc.in_step_worker(group_slice, group, stepped, svc.step_gate)
            # The ended runs' last cases, written together: the buffer commits them in one transaction.
            await asyncio.gather(*(write(order[k]) for k in ending))
            await asyncio.gather(*(write(i) for i in order
                                   if runs[i].flush_due and not runs[i].finished and results[i] is None))
            if not group.finished and await http.is_disconnected():
                for i in order:
                    if not runs[i].finished:
                        runs[i].stopped = "client_gone"  # nobody will read the answer: free the thread
        await asyncio.gather(*(write(i) for i in order
                               if results[i] is None and (runs[i].flush_due or runs[i].stopped == "client_gone")))
        for i in order:
            if results[i] is None:
                entries[i].unflushed = False
    except BaseException:
        for i in order:
            entries[i].refresh()  # a slice may not have published its last steps
        raise
    finally:
        stats = {i: runs[i].stats() for i in order}
        totals = {}
        for i in order:
            if runs[i].done:
                _add(totals.setdefault(entries[i].solver, {}), stats[i])
        for solver, summed in totals.items():  # once per solver kind: the counters' labels cost per call
            svc.metrics.record_steps(solver, summed)
    return {i: runs[i] for i in order}, stats


def _add(totals, stats):
    """Sum a run's StepStats-shaped counts into `totals`."""
    for key in ("steps", "arbiters", "learned", "converged"):
        totals[key] = totals.get(key, 0) + stats.get(key, 0)
    reasons = totals.setdefault("deferral_reasons", {})
    for reason, count in stats["deferral_reasons"].items():
        reasons[reason] = reasons.get(reason, 0) + count

