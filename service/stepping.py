"""Stepping a request's worlds: the checks before, the slices on the stepping threads, the buffer
writes between them, and the answer after; shared by the single and the batch step routes."""
import logging

from engine.actions import Actions
from engine.scene import SceneError
from service.admission import over_budget
from service.errors import ApiError

log = logging.getLogger("hybrid_impulse.service")

# Seconds of stepping a request gets on a stepping thread before it queues again behind the others.
SLICE_S = 0.02
# A run whose steps x (bodies + arbiters x passes) is at most this steps on the event loop, for at
# most INLINE_S: a small step costs less than the hand-off to a thread, and /healthz waits no longer.
INLINE_WORK = 1000
INLINE_S = 0.001


def buffer_unavailable(entry, run, exc):
    step = entry.world.step_count
    done = run.done if run is not None else 0
    log.warning("deferral buffer unavailable (world %s at step %d): %s", entry.world_id, step, exc)
    return ApiError(503, f"the deferral buffer cannot store this world's deferred cases ({exc}); the world "
                         f"advanced {done} steps of this request and is at step {step}; its cases are kept "
                         "in memory and written by its next request", code="buffer_unavailable",
                    extra={"world_id": entry.world_id, "step": step, "steps_done": done})


def advance_slice(run, entry, seconds):
    """Step the run for up to `seconds`; the list then shows the step it reached, and a run that
    ends here notes its state hash."""
    run.advance(seconds)
    entry.refresh()
    if run.finished:
        run.end()


def step_slice(run, entry, gate):
    """One slice of a request on a stepping thread, within the gate; a run that ends here writes
    its last cases on this thread, past the gate."""
    with gate:
        advance_slice(run, entry, SLICE_S)
    if run.finished:
        run.flush()


def runs_inline(runs, entries):
    """Whether the runs, all not yet started, are small enough together (INLINE_WORK, from their
    worlds' arbiters now) to start on the event loop."""
    work = 0
    for run, entry in zip(runs, entries):
        if run.done:
            return False
        work += run.steps * (run.world.n_bodies + run.world.arbiter_count * entry.passes)
    return work <= INLINE_WORK


async def slices(svc, entry, run):
    """Advance the run to its end or its next due flush: a small run's first slice on the event
    loop (its cases, if any, written on a buffer thread), the rest on the stepping threads."""
    if runs_inline([run], [entry]):
        advance_slice(run, entry, INLINE_S)
        if run.finished:
            if has_cases(run):
                await flush(svc, entry, run)
            else:
                run.flush()  # nothing to write: no I/O on the loop
        return
    await writing(entry, run, svc.in_step_worker, step_slice, run, entry, svc.step_gate)


def group_slice(group, entries, gate, seconds=SLICE_S):
    """One slice of a batch (service/group_run.py) on a stepping thread within the gate, or on the
    event loop (a null gate, INLINE_S); the list then shows where each world got. Runs that ended
    in it note their state hashes; those with no cases to write are flushed here (nothing to wait
    for), and the indexes of the others are returned, for the caller to write all at once (the
    buffer commits them together)."""
    runs = group.runs
    with gate:
        moving = [i for i, run in enumerate(runs) if run.runnable]
        group.advance(seconds)
        for i in moving:
            entries[i].refresh()
        ending = [i for i, run in enumerate(runs) if run.finished and not run.ended]
        for i in ending:
            runs[i].end()
    writing = []
    for i in ending:
        if has_cases(runs[i]):
            writing.append(i)
        else:
            runs[i].flush()
    return writing


def has_cases(run):
    """Whether the run's solver may hold cases to write (one that cannot say is assumed to)."""
    if not run.flushable:
        return False
    pending = getattr(run.world.solver, "pending_cases", None)
    return pending is None or pending() > 0


async def writing(entry, run, in_thread, fn, *args):
    """`in_thread(fn, *args)`, which may write the buffer; a failed write keeps the cases and answers 503."""
    try:
        await in_thread(fn, *args)
    except OSError as exc:  # learner.buffer.BufferUnavailable is an OSError
        entry.unflushed = True
        raise buffer_unavailable(entry, run, exc) from None


async def flush(svc, entry, run):
    if run.flushable:
        await writing(entry, run, svc.in_buffer_writer, run.flush)
        entry.unflushed = False


async def flush_dropped(svc):
    """Write what removed worlds' solvers still hold; once one fails, it and the rest wait for the next time."""
    dropped = svc.worlds.dropped
    while dropped:
        solver = dropped.popleft()
        try:
            await svc.in_buffer_writer(solver.flush)
        except OSError:
            dropped.appendleft(solver)
            return


def check_steppable(entry, settings):
    """ApiError(409) unless the entry's world can step: finite, and within its budgets."""
    world = entry.world
    if not world.is_finite():
        raise ApiError(409, "the world's state is no longer finite; GET it to inspect, reset or delete it",
                       code="non_finite_state")
    reason = over_budget(world.arbiter_count, entry.passes, settings.max_pairs, settings.max_step_work)
    if reason is not None:
        raise ApiError(409, f"the world is over its budget: {reason}; reset or delete it", code="over_budget")


def check_expected_step(entry, expected, field="expected_step"):
    """ApiError(409, step_mismatch) if the request expects the world at another step than it is:
    a retried request, whose first try was stepped, steps nothing twice."""
    step = entry.world.step_count
    if expected is not None and expected != step:
        raise ApiError(409, f"the world is at step {step}, not {expected}; nothing was stepped (GET the world "
                            "to see its state)", field=field, code="step_mismatch",
                       extra={"world_id": entry.world_id, "step": step})


def parse_actions(world, actions, field="actions"):
    """engine.actions.Actions of a request's actions for `world` (None for none), or ApiError(422)
    naming the field."""
    if not actions:
        return None
    try:
        return Actions.parse(world, [a.model_dump(exclude_none=True) for a in actions or ()], field)
    except SceneError as exc:
        raise ApiError(422, exc.message, field=exc.field, code="invalid_action") from None


def stepped_body(entry, run, packed, contacts=None, stats=None):
    """WorldStepped's body, keys in its order: the summary the last slice published, after its
    last step; `stats`, the run's if the caller has them already."""
    out = entry.detail(entry.listed, hashed=run.state_hash, packed=packed)
    out["stats"] = stats if stats is not None else run.stats()
    out["contact_points"] = contacts
    out["truncated"] = run.truncated
    out["truncated_reason"] = run.stopped if run.truncated else None
    return out
