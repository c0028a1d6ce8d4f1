"""Which deferred cases a world sends to the buffer: a budget per simulated second, spent on the
most informative ones.

Every step offers its deferred arbiters with a priority: +inf outside the model's domain, else
the certificate residual in tolerances (how far the answer kept was from satisfying its
contacts). Within each second of simulated time a world keeps at most `per_second` cases,
the highest priorities first, and near-duplicates (the buffer's key: features rounded to
float16) count once, so a resting or repeating scene adds almost nothing after its first
second. `take()` hands over what is due (the caller writes it durably in one transaction);
cases whose write failed are given back with `keep()` and offered again first.
"""
import numpy as np

from learner.buffer import Cases

DEFAULT_PER_SECOND = 256
# Keys already written by this world, remembered so a repeating state is not offered again.
SEEN_KEYS = 65536


class CaseBudget:
    def __init__(self, per_second, dt):
        if isinstance(per_second, bool) or not isinstance(per_second, (int, np.integer)) or per_second < 0:
            raise ValueError(f"cases_per_second: must be an integer >= 0, got {per_second!r}")
        self.per_second = int(per_second)
        self.window_steps = max(1, int(round(1.0 / dt)))
        self.step_in_window = 0
        self.spent = 0
        self.offered = 0
        self.dropped = 0
        self._pool = []  # (Cases, priority)
        self._pool_rows = 0
        self._retry = []
        self._seen = set()

    def offer(self, cases, priority):
        """Add a step's deferred cases (Cases, with their priorities) to this second's pool."""
        if len(cases) == 0 or self.per_second == 0:
            self.dropped += len(cases)
            self.offered += len(cases)
            return
        self.offered += len(cases)
        self._pool.append((cases, np.asarray(priority, dtype=np.float64)))
        self._pool_rows += len(cases)
        if self._pool_rows > 4 * self.per_second:
            self._prune(self.per_second - self.spent, settle=False)

    def end_step(self):
        """Count a step; at the end of a simulated second the pool is settled and a new budget
        starts. Returns True when cases are due (the caller then calls take())."""
        self.step_in_window += 1
        if self.step_in_window < self.window_steps:
            return False
        due = self._settle()
        self.step_in_window = 0
        self.spent = 0
        return due

    def take(self):
        """The cases due now (one Cases batch, or None): failed writes first, then the pool's best
        within what is left of this second's budget."""
        self._settle()
        batches, self._retry = self._retry, []
        if not batches:
            return None
        return Cases.concat(batches)

    def keep(self, cases):
        """Give back cases whose write failed; they are offered first next time."""
        if cases is not None and len(cases):
            self._retry.append(cases)

    def pending(self):
        return sum(len(c) for c in self._retry) + self._pool_rows

    def _settle(self):
        """Move the pool's best (within budget, duplicates merged) to the due list."""
        if self._pool:
            chosen = self._prune(self.per_second - self.spent, settle=True)
            if chosen is not None:
                self._retry.append(chosen)
                self.spent += len(chosen)
            self._pool, self._pool_rows = [], 0
        return bool(self._retry)

    def _prune(self, room, settle):
        """Keep the pool's `room` best distinct unseen cases; returns them as one batch (or None).
        Settling also remembers their keys, so later seconds do not offer them again."""
        cases = Cases.concat([c for c, _ in self._pool])
        priority = np.concatenate([p for _, p in self._pool])
        keys = cases.keys()
        order = np.argsort(-priority, kind="stable")
        keep = []
        picked = set()
        for i in order:
            if len(keep) >= max(room, 0):
                break
            key = keys[i]
            if key in picked or key in self._seen:
                continue
            picked.add(key)
            keep.append(i)
        self.dropped += len(cases) - len(keep)
        if settle:
            if len(self._seen) > SEEN_KEYS:
                self._seen.clear()
            self._seen.update(picked)
        index = np.array(sorted(keep), dtype=np.int64)
        chosen = cases.subset(index) if index.size else None
        self._pool, self._pool_rows = ([(chosen, priority[index])] if chosen is not None else []), len(index)
        return chosen
