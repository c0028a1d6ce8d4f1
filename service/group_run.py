"""A group of worlds stepped together, in lockstep: one step of each in turn, in slices, the
batch route's whole stepping (docs/DESIGN.md, batch steps).

Every world steps through its own StepRun, the same path as a single step request, so the
same budgets hold and the same actions give the same bits; the group adds only the order. Its
rounds are where the worlds of one group could share work (hybrid worlds, one batched network
forward over all their arbiters): `advance` is the one function that steps them.
"""
import math
import time


class GroupRun:
    """StepRuns of distinct worlds, sharing one RequestWork, advanced round by round."""

    def __init__(self, runs):
        self.runs = list(runs)
        self._cursor = 0  # the next run of the round under way

    @property
    def finished(self):
        return all(run.finished for run in self.runs)

    def advance(self, seconds=math.inf):
        """Step one run after another, a round at a time, until `seconds` have passed or no run can
        step (finished, or due a flush); the next call carries on where this one stopped, so every
        run gets its turn whatever the slices (in a worker thread)."""
        start = time.perf_counter()
        runs = self.runs
        idle = 0  # runs passed over in a row: a whole round of them and none can step
        while runs and idle < len(runs):
            run = runs[self._cursor]
            self._cursor = (self._cursor + 1) % len(runs)
            if not run.runnable:
                idle += 1
                continue
            idle = 0
            run.step_once()
            if time.perf_counter() - start >= seconds:
                return
