"""How much work a world is: its candidate body pairs and the solver passes each step makes over them.

A step's cost grows with the arbiters (touching body pairs) times the passes over them, and a
scene within every body limit can still make nearly every pair touch (`overlap` at 99 % on a
44 x 45 grid: about two million arbiters). Worlds are admitted only if their pairs, and pairs
times passes, fit the server's budgets; stepping checks the same after every step, since boxes
can fall into a heap they did not start in.
"""
import numpy as np

from engine.broadphase import rotated_bounds, rotations
from engine.options import SoftStepOptions

# Bytes the engine keeps per arbiter (29 floats and 5 integers in its flat store), for messages.
ARBITER_BYTES = (29 + 5) * 8
# Rows of the sorted bounds compared per chunk when counting exactly: bounded memory per chunk.
CHUNK_ROWS = 64


def passes_per_step(world):
    """Contact passes one step makes over each arbiter, at most: iterations, a certified scene's
    max_iterations, or substeps x (biased + relax)."""
    options = world.scene.solver
    if getattr(options, "certify", False):
        return max(1, int(options.max_iterations))
    if isinstance(options, SoftStepOptions):
        return max(1, options.substeps * (options.iterations + options.relax_iterations))
    return max(1, int(world.iterations))


def candidate_pairs(world, limit):
    """Body pairs whose bounds overlap now (the broad phase's candidates): a count that is at most
    `limit` exactly when the true count is (an upper bound or the exact number), else a number
    over `limit`. Static-static pairs never collide and are skipped."""
    n = world.n_bodies
    if n < 2:
        return 0
    box = rotated_bounds(world.pos, *rotations(world.angle), world.half, world.method.contact_margins(world))
    static = world.inv_mass == 0.0
    best = None
    for sweep, other in ((0, 1), (1, 0)):  # the axis along which fewer bounds overlap
        order = np.argsort(box[:, sweep], kind="stable")
        lo, hi = box[order, sweep], box[order, sweep + 2]
        # Row i's candidates along the sweep are the rows after it that start before it ends.
        ahead = np.maximum(np.searchsorted(lo, hi, side="right") - np.arange(n) - 1, 0)
        total = int(ahead.sum())
        if best is None or total < best[0]:
            best = (total, order, ahead, other)
    total, order, ahead, other = best
    if total <= limit:
        return total  # an upper bound that already fits
    sorted_box, sorted_static = box[order], static[order]
    lo_o, hi_o = sorted_box[:, other], sorted_box[:, other + 2]
    count = 0
    for start in range(0, n, CHUNK_ROWS):
        rows = np.arange(start, min(n, start + CHUNK_ROWS))
        k = ahead[rows]
        if not k.any():
            continue
        i = np.repeat(rows, k)
        first = np.cumsum(k) - k
        j = i + 1 + (np.arange(i.shape[0]) - np.repeat(first, k))
        touching = (lo_o[j] <= hi_o[i]) & (lo_o[i] <= hi_o[j]) & ~(sorted_static[i] & sorted_static[j])
        count += int(np.count_nonzero(touching))
        if count > limit:
            return count
    return count


def over_budget(pairs, passes, max_pairs, max_step_work):
    """Why `pairs` arbiters at `passes` passes each break a budget (a sentence), or None."""
    if pairs > max_pairs:
        return (f"{pairs} candidate body pairs (overlapping bounds, about {pairs * ARBITER_BYTES // 1_048_576} MiB "
                f"of contacts) in one world; this server allows at most {max_pairs} "
                "(max_pairs: --max-pairs, HYBRID_IMPULSE_MAX_PAIRS)")
    if pairs * passes > max_step_work:
        return (f"{pairs} candidate body pairs x {passes} solver passes = {pairs * passes} pair-passes per step; "
                f"this server allows at most {max_step_work} "
                "(max_step_work: --max-step-work, HYBRID_IMPULSE_MAX_STEP_WORK)")
    return None
