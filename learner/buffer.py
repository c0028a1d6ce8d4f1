"""The online-training buffer: every deferred case, with its analytic answer, in SQLite (WAL):
durable, de-duplicated, bounded, group-committed off the step's path (docs/DESIGN.md, the buffer)."""
import dataclasses
import sqlite3
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEFAULT_MAX_CASES = 200_000


class BufferUnavailable(OSError):
    """The buffer cannot be opened or a commit failed (disk full, read-only directory): nothing
    of the failed append is stored, and the caller keeps its cases to retry."""

SCHEMA = """
CREATE TABLE IF NOT EXISTS cases (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    key BLOB NOT NULL UNIQUE,
    created REAL NOT NULL,
    scene TEXT,
    reason TEXT NOT NULL,
    model_version TEXT,
    method TEXT NOT NULL,
    feature_spec TEXT NOT NULL,
    n_features INTEGER NOT NULL,
    features BLOB NOT NULL,
    pk BLOB NOT NULL,
    label BLOB NOT NULL,
    scale REAL NOT NULL,
    m_eff REAL NOT NULL,
    g_dt REAL NOT NULL,
    count INTEGER NOT NULL,
    friction REAL NOT NULL
)
"""
# What load() returns besides the blobs (features, pk, label), with their dtypes.
COLUMNS = {"id": np.int64, "scale": np.float64, "m_eff": np.float64, "g_dt": np.float64, "count": np.int64,
           "friction": np.float64, "reason": object, "scene": object}


def row_bytes(a):
    """Each row of a 2-d array as one void value: the row's bytes, comparable and hashable."""
    a = np.ascontiguousarray(a)
    return a.view(np.dtype((np.void, a.shape[1] * a.itemsize))).ravel()


def rounded(features):
    """Each row's features rounded to float16 (about three significant digits), as one void
    value per row: equal values are near-duplicates."""
    return row_bytes(np.clip(features, -6e4, 6e4).astype(np.float16))


# A batch's row-aligned arrays (the rest of a Cases is one value for the whole batch).
ROW_ARRAYS = ("features", "pk", "label", "scale", "m_eff", "count", "friction", "reason")


def finite_rows(features, pk, label, scale, m_eff, friction):
    """(N,) True where every number of the row is finite, the features as stored (float32, so a
    finite float64 past 3.4e38 counts as infinite)."""
    with np.errstate(over="ignore"):
        keep = np.isfinite(np.asarray(features, np.float32)).all(axis=1)
    keep &= np.isfinite(pk).all(axis=1) & np.isfinite(label).all(axis=1)
    return keep & np.isfinite(scale) & np.isfinite(m_eff) & np.isfinite(friction)


@dataclass
class Cases:
    """A batch of deferred arbiter solves (row-aligned arrays)."""

    features: np.ndarray   # (N, F)
    pk: np.ndarray         # (N, 4) impulses after the cheap iterations
    label: np.ndarray      # (N, 4) the analytic answer
    scale: np.ndarray      # (N,) tolerance scale the features were divided by
    m_eff: np.ndarray      # (N,)
    count: np.ndarray      # (N,) contacts in use
    friction: np.ndarray   # (N,)
    reason: np.ndarray     # (N,) str
    g_dt: float
    method: str
    feature_spec: str
    scene: str | None = None
    model_version: str | None = None

    def __len__(self):
        return self.features.shape[0]

    @staticmethod
    def concat(batches):
        """One batch from several of the same world (same method, spec, scene, model, g*dt)."""
        return dataclasses.replace(batches[0], **{name: np.concatenate([getattr(b, name) for b in batches])
                                                  for name in ROW_ARRAYS})

    def finite(self):
        """The batch without its rows that hold a non-finite number: a blown-up world's cases
        teach nothing, and SQLite stores NaN as NULL, which the table's columns refuse."""
        keep = finite_rows(self.features, self.pk, self.label, self.scale, self.m_eff, self.friction)
        if keep.all():
            return self
        return dataclasses.replace(self, **{name: getattr(self, name)[keep] for name in ROW_ARRAYS})

    def keys(self):
        """Near-duplicate keys: features rounded to float16, prefixed by the spec."""
        prefix = f"{self.method}|{self.feature_spec}|".encode()
        return [prefix + row for row in rounded(self.features).tolist()]


@dataclass(eq=False)
class _Queued:
    """One append's rows, waiting for the commit that makes them durable."""

    rows: list
    done: bool = False
    stored: int = 0
    error: BaseException | None = None


class DeferralBuffer:
    # What the database driver raises when a commit or read fails (answered as BufferUnavailable).
    DATABASE_ERRORS = (sqlite3.Error,)

    def __init__(self, path, max_cases=DEFAULT_MAX_CASES):
        self.path = Path(path)
        self._prepare(max_cases)
        self._db = self._open()

    def _prepare(self, max_cases):
        """The bound, and the locks and queue of the group commit (every backend's)."""
        if max_cases < 1:
            raise ValueError("max_cases must be at least 1")
        self.max_cases = int(max_cases)
        self._lock = threading.Lock()  # the connection
        self._queue_lock = threading.Lock()  # appends waiting for a commit
        self._queue = []
        self._writer = None  # the thread `submit` appends on, started on first use

    def _open(self):
        """The SQLite connection, the table made if new (learner/buffer_pg.py opens PostgreSQL instead)."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=30.0)
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=FULL")
            db.execute(SCHEMA)
        except (OSError, sqlite3.Error) as exc:
            raise BufferUnavailable(f"cannot open the deferral buffer at {self.path}: {exc}") from exc
        return db

    # ------------------------------------------------------------------ writing

    def append(self, cases):
        """Store a Cases batch, less its non-finite rows; returns how many new rows were stored
        (durable on return)."""
        if cases is not None:
            cases = cases.finite()
        if cases is None or len(cases) == 0:
            return 0
        entry = _Queued(self._rows(cases))
        with self._queue_lock:
            self._queue.append(entry)
        with self._lock:
            if not entry.done:  # nobody took it along yet: commit everything queued so far
                with self._queue_lock:
                    group, self._queue = self._queue, []
                self._commit(group)
        if entry.error is not None:
            if isinstance(entry.error, (OSError, *self.DATABASE_ERRORS)):
                raise BufferUnavailable(f"deferral buffer commit failed: {entry.error}") from entry.error
            raise entry.error
        return entry.stored

    def submit(self, cases):
        """append() on the buffer's writer thread; returns a Future of the count stored."""
        with self._queue_lock:
            if self._writer is None:
                self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="buffer-writer")
            writer = self._writer
        return writer.submit(self.append, cases)

    def _rows(self, cases):
        """The table's rows for a batch; each column converted at once (a void view's tolist()
        gives one bytes object per row)."""
        f32 = np.ascontiguousarray(cases.features, dtype=np.float32)
        blobs = [row_bytes(a).tolist() for a in (f32, np.asarray(cases.pk, np.float64),
                                                 np.asarray(cases.label, np.float64))]
        now, scene, version, method, spec, width = (time.time(), cases.scene, cases.model_version, cases.method,
                                                    cases.feature_spec, f32.shape[1])
        reasons = [str(r) for r in cases.reason.tolist()]
        columns = (cases.keys(), reasons, *blobs, np.asarray(cases.scale, np.float64).tolist(),
                   np.asarray(cases.m_eff, np.float64).tolist(), np.asarray(cases.count, np.int64).tolist(),
                   np.asarray(cases.friction, np.float64).tolist())
        g_dt = float(cases.g_dt)
        return [(key, now, scene, reason, version, method, spec, width, features, pk, label, scale, m_eff, g_dt,
                 count, friction)
                for key, reason, features, pk, label, scale, m_eff, count, friction in zip(*columns)]

    def _commit(self, group):
        """One transaction for a group of queued appends (the connection lock is held).

        Every entry is marked done only after COMMIT: its writer may then acknowledge it. If the
        transaction fails, none of them is stored and each writer raises the error.
        """
        try:
            self._write_group(group)
        except BaseException as exc:
            for entry in group:
                entry.stored, entry.error = 0, exc
        for entry in group:
            entry.done = True

    def _write_group(self, group):
        """The group's rows and the bound in one committed transaction, each entry's `stored` set."""
        db = self._db
        db.execute("BEGIN IMMEDIATE")
        try:
            for entry in group:
                before = db.total_changes
                db.executemany(
                    "INSERT OR IGNORE INTO cases (key, created, scene, reason, model_version, method,"
                    " feature_spec, n_features, features, pk, label, scale, m_eff, g_dt, count, friction)"
                    " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", entry.rows)
                entry.stored = db.total_changes - before
            excess = db.execute("SELECT COUNT(*) FROM cases").fetchone()[0] - self.max_cases
            if excess > 0:
                db.execute("DELETE FROM cases WHERE id IN (SELECT id FROM cases ORDER BY id LIMIT ?)", (excess,))
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            raise

    # ------------------------------------------------------------------ reading

    @contextmanager
    def _reading(self):
        """The connection, for a read; a database damaged or gone since it opened is BufferUnavailable."""
        with self._lock:
            try:
                yield self._db
            except sqlite3.Error as exc:
                raise BufferUnavailable(f"cannot read the deferral buffer at {self.path}: {exc}") from exc

    def size(self):
        with self._reading() as db:
            return db.execute("SELECT COUNT(*) FROM cases").fetchone()[0]

    def summary(self):
        with self._reading() as db:
            size = db.execute("SELECT COUNT(*) FROM cases").fetchone()[0]
            by_reason = dict(db.execute("SELECT reason, COUNT(*) FROM cases GROUP BY reason").fetchall())
            by_scene = dict(db.execute("SELECT COALESCE(scene, ''), COUNT(*) FROM cases GROUP BY scene").fetchall())
        return {"size": size, "by_reason": by_reason, "by_scene": by_scene}

    def load(self, method, feature_spec):
        """All stored cases of one method and feature spec as arrays (plus their ids)."""
        with self._reading() as db:
            rows = db.execute(
                f"SELECT {', '.join(COLUMNS)}, n_features, features, pk, label FROM cases"
                " WHERE method = ? AND feature_spec = ? ORDER BY id", (method, feature_spec)).fetchall()
        return loaded_arrays(rows)

    def close(self):
        with self._queue_lock:
            writer, self._writer = self._writer, None
        if writer is not None:
            writer.shutdown(wait=True)
        with self._lock:
            self._db.close()


def loaded_arrays(rows):
    """`load`'s arrays from the selected rows (COLUMNS, then n_features and the three blobs), less
    any row holding a non-finite number."""
    columns = list(zip(*rows)) or [()] * (len(COLUMNS) + 4)
    out = {name: np.array(values, dtype=dtype) for (name, dtype), values in zip(COLUMNS.items(), columns)}
    width = rows[0][len(COLUMNS)] if rows else 0
    for name, values, dtype, size in zip(("features", "pk", "label"), columns[-3:],
                                         (np.float32, np.float64, np.float64), (width, 4, 4)):
        blob = np.frombuffer(b"".join(values), dtype=dtype).reshape(len(rows), size)
        out[name] = blob.astype(np.float64, copy=False)
    # Rows stored before append() refused non-finite ones would poison a retrain.
    keep = finite_rows(out["features"], out["pk"], out["label"], out["scale"], out["m_eff"], out["friction"])
    if not keep.all():
        out = {name: values[keep] for name, values in out.items()}
    return out
