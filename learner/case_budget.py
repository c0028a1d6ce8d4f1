"""Which deferred cases a world sends to the buffer: a budget per simulated second, spent on the
most informative ones.

Every step offers its deferred arbiters with a priority: +inf outside the model's domain, else
the certificate residual in tolerances (how far the answer kept was from satisfying its
contacts). Within each second of simulated time a world keeps at most `per_second` cases,
the highest priorities first, and near-duplicates (the buffer's key: features rounded to
float16) count once, so a resting or repeating scene adds almost nothing after its first
second. A step hands over its arrays and the rows it defers, nothing is copied until the second
is settled; `take()` then returns what is due (the caller writes it durably in one
transaction), and cases whose write failed are given back with `keep()` and go first next time.
"""
import numpy as np

from learner.buffer import Cases

DEFAULT_PER_SECOND = 128
# Keys already written by this world, remembered so a repeating state is not offered again.
SEEN_KEYS = 65536
# Pooled rows beyond this many budgets are pruned to the best two budgets, by priority alone.
POOL_BUDGETS = 4
POLICY = ("per world and simulated second: out of the model's domain first, then by certificate residual; "
          "near-duplicates (features rounded to float16) once; cases a world wrote before not again")
FIELDS = ("features", "pk", "label", "scale", "m_eff", "count", "friction", "reason")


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
        self._pool = []  # (rows, arrays in FIELDS order, priorities of the rows, meta)
        self._pool_rows = 0
        self._retry = []
        self._seen = set()
        self._floor = -np.inf  # priorities at or below this cannot make this second's cut

    def worth(self, priority):
        """Which of a step's cases (by priority) could still make this second's cut."""
        return priority > self._floor

    def offer(self, rows, arrays, priority, meta):
        """A step's deferred `rows` of its `arrays` (FIELDS' order, whole step; kept by reference,
        so they must not change afterwards), their priorities, and the Cases metadata
        (g_dt, method, feature_spec, scene, model_version)."""
        self.offered += rows.shape[0]
        if rows.shape[0] == 0:
            return
        if self.per_second == 0:
            self.dropped += rows.shape[0]
            return
        self._pool.append((rows, arrays, priority, meta))
        self._pool_rows += rows.shape[0]
        if self._pool_rows > POOL_BUDGETS * self.per_second:
            self._pool = [self._gathered(self._best(2 * (self.per_second - self.spent), None))]
            self._pool_rows = len(self._pool[0][0])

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
        return Cases.concat(batches) if batches else None

    def keep(self, cases):
        """Give back cases whose write failed; they are offered first next time."""
        if cases is not None and len(cases):
            self._retry.append(cases)

    def pending(self):
        return sum(len(c) for c in self._retry) + self._pool_rows

    def _settle(self):
        """Move the pool's best (within budget, near-duplicates merged, none written before) to
        the due list."""
        if self._pool:
            chosen = self._cases(self._best(self.per_second - self.spent, self._seen))
            if chosen is not None:
                self._retry.append(chosen)
                self.spent += len(chosen)
            self._pool, self._pool_rows = [], 0
        self._floor = -np.inf
        return bool(self._retry)

    def _best(self, room, seen):
        """(entry, row) pairs of the pool's `room` highest priorities. With `seen` (a set of keys
        it extends), near-duplicates count once and keys already in it are skipped."""
        room = max(room, 0)
        entry = np.concatenate([np.full(p[2].shape[0], i) for i, p in enumerate(self._pool)])
        row = np.concatenate([p[0] for p in self._pool])
        priority = np.concatenate([p[2] for p in self._pool])
        order = np.argsort(-priority, kind="stable")
        if seen is None:
            keep = order[:room]
            if keep.shape[0] == room and room:
                self._floor = max(self._floor, float(priority[keep[-1]]))
        else:
            # Keys only for the best few: enough candidates to fill the room after merging.
            candidates = order[:4 * room + 64]
            features = np.concatenate([self._pool[entry[i]][1][0][row[i]][None] for i in candidates]) \
                if candidates.shape[0] else np.zeros((0, 1))
            q = np.ascontiguousarray(np.clip(features, -6e4, 6e4).astype(np.float16))
            rounded = q.view(np.dtype((np.void, q.shape[1] * q.itemsize))).ravel()
            _, first = np.unique(rounded, return_index=True)
            keep = []
            for i in np.sort(first):
                if len(keep) >= room:
                    break
                key = rounded[i].tobytes()
                if key not in seen:
                    keep.append(candidates[i])
                    seen.add(key)
            if len(seen) > SEEN_KEYS:
                seen.clear()
            keep = np.asarray(keep, dtype=np.int64)
        self.dropped += priority.shape[0] - keep.shape[0]
        keep = np.sort(keep)
        return entry[keep], row[keep], priority[keep]

    def _gathered(self, picked):
        """The picked pairs as one pool entry (rows 0..n-1 of gathered arrays)."""
        entries, rows, priority = picked
        cases = self._cases(picked)
        if cases is None:
            return np.zeros(0, np.int64), tuple(np.zeros(0) for _ in FIELDS), priority, None
        arrays = tuple(getattr(cases, name) for name in FIELDS)
        meta = (cases.g_dt, cases.method, cases.feature_spec, cases.scene, cases.model_version)
        return np.arange(len(cases)), arrays, priority, meta

    def _cases(self, picked):
        """The picked pairs as one Cases batch (or None)."""
        entries, rows, _ = picked
        if entries.shape[0] == 0:
            return None
        parts = []
        for i in np.unique(entries):
            index = rows[entries == i]
            _, arrays, _, meta = self._pool[i]
            g_dt, method, feature_spec, scene, model_version = meta
            parts.append(Cases(*(a[index] for a in arrays), g_dt=g_dt, method=method, feature_spec=feature_spec,
                               scene=scene, model_version=model_version))
        return Cases.concat(parts)
