"""Which deferred cases a world sends to the buffer: a budget per simulated second, spent on the
most informative ones (docs/DESIGN.md, the buffer)."""
import numba
import numpy as np

from learner.buffer import Cases, rounded
from learner.gate import CODE_NAMES

REASON_NAMES = np.array(CODE_NAMES, dtype=object)

DEFAULT_PER_SECOND = 64
# Keys already written by this world, remembered so a repeating state is not offered again.
SEEN_KEYS = 65536
# Pooled rows beyond this many budgets are pruned to the best two budgets, by priority alone.
POOL_BUDGETS = 4
# A step offers at most this many times its even share of the second's budget (its best rows).
STEP_SHARE = 4
POLICY = ("per world and simulated second: out of the model's domain first, then by certificate residual; "
          "near-duplicates (features rounded to float16) once; cases a world wrote before not again")
# A step's arrays, in this order; `codes` are the gate's codes (named when the cases are made).
FIELDS = ("features", "pk", "label", "scale", "m_eff", "count", "friction", "codes")


@numba.njit(cache=True)
def best_offers(deferred, priority, floor, room):
    """The deferred rows of the `room` highest priorities above `floor`, best first: what a step
    offers (CaseBudget.cut gives floor and room)."""
    if room <= 0:
        return np.zeros(0, np.int64)
    rows = np.flatnonzero(deferred & (priority > floor))
    if rows.shape[0] > room:
        rows = rows[np.argsort(-priority[rows], kind="mergesort")[:room]]
    return rows


class CaseBudget:
    def __init__(self, per_second, dt):
        if isinstance(per_second, bool) or not isinstance(per_second, (int, np.integer)) or per_second < 0:
            raise ValueError(f"cases_per_second: must be an integer >= 0, got {per_second!r}")
        self.per_second = int(per_second)
        self.window_steps = max(1, int(round(1.0 / dt)))
        self.step_in_window = 0
        self.spent = 0
        self._step_room = max(1, -(-STEP_SHARE * self.per_second // self.window_steps))
        self._capacity = POOL_BUDGETS * self.per_second + self._step_room
        self._pool = None  # FIELDS' arrays, `_capacity` rows each, made on the first offer
        self._priority = np.empty(self._capacity)
        self._meta_of = np.empty(self._capacity, np.int64)  # each row's index into _metas
        self._metas = []
        self._n = 0
        self._retry = []
        self._seen = set()
        self._floor = -np.inf  # priorities at or below this cannot make this second's cut

    def cut(self):
        """(floor, room): a step need offer only its `room` best cases with priorities above
        `floor` (the rest could not make this second's cut)."""
        return (self._floor, self._step_room if self.per_second else 0)

    def offer(self, arrays, priority, meta):
        """A step's offered rows (FIELDS' order, best_offers' picks within cut(), best first), their
        priorities and the Cases metadata (g_dt, method, feature_spec, scene, model_version, and a
        reason for every row or None for the codes' own). The rows are copied into the pool."""
        k = priority.shape[0]
        if k == 0:
            return
        if self._pool is None:
            self._pool = tuple(np.empty((self._capacity,) + a.shape[1:], a.dtype) for a in arrays)
        if self._n + k > self._capacity:
            self._compact(self._best(2 * (self.per_second - self.spent), None))
        n = self._n
        for pool, values in zip(self._pool, arrays):
            pool[n:n + k] = values
        self._priority[n:n + k] = priority
        if not self._metas or self._metas[-1] != meta:
            self._metas.append(meta)
        self._meta_of[n:n + k] = len(self._metas) - 1
        self._n += k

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
        return sum(len(c) for c in self._retry) + self._n

    def _settle(self):
        """Move the pool's best (within budget, near-duplicates merged, none written before) to
        the due list."""
        if self._n:
            chosen = self._cases(self._best(self.per_second - self.spent, self._seen))
            if chosen is not None:
                self._retry.append(chosen)
                self.spent += len(chosen)
            self._n = 0
            self._metas = []
        self._floor = -np.inf
        return bool(self._retry)

    def _best(self, room, seen):
        """Pool rows of the `room` highest priorities, in pool order. With `seen` (a set of keys
        it extends), near-duplicates count once and keys already in it are skipped."""
        room = max(room, 0)
        priority = self._priority[:self._n]
        order = np.argsort(-priority, kind="stable")
        if seen is None:
            keep = order[:room]
            if keep.shape[0] == room and room:
                self._floor = max(self._floor, float(priority[keep[-1]]))
        else:
            candidates = order[:4 * room + 64]
            keep, picked = [], set()
            for i, key in enumerate(rounded(self._pool[0][candidates]).tolist()):
                if len(keep) >= room:
                    break
                if key not in picked and key not in seen:
                    picked.add(key)
                    keep.append(candidates[i])
            seen |= picked
            if len(seen) > SEEN_KEYS:
                seen.clear()
            keep = np.asarray(keep, dtype=np.int64)
        return np.sort(keep)

    def _compact(self, index):
        """Keep only the pool rows at `index`, moved to the front."""
        for pool in (*self._pool, self._priority, self._meta_of):
            pool[:index.shape[0]] = pool[index]
        self._n = index.shape[0]

    def _cases(self, index):
        """The pool rows at `index` as one Cases batch (or None)."""
        if index.shape[0] == 0:
            return None
        parts = []
        for m in np.unique(self._meta_of[index]):
            mine = index[self._meta_of[index] == m]
            g_dt, method, feature_spec, scene, model_version, reason = self._metas[m]
            *values, codes = (pool[mine] for pool in self._pool)
            names = REASON_NAMES[codes] if reason is None else np.full(mine.shape[0], reason, dtype=object)
            parts.append(Cases(*values, names, g_dt=g_dt, method=method, feature_spec=feature_spec, scene=scene,
                               model_version=model_version))
        return Cases.concat(parts)
