"""The deferral buffer in PostgreSQL (psycopg 3), which shards on several processes or machines
share: the SQLite buffer's group commit, with the same durability (an append returns once its
transaction has committed, `synchronous_commit` on), dedupe (the key is UNIQUE and a repeated one
is skipped, `ON CONFLICT DO NOTHING`) and bound (`max_cases`, the oldest dropped first).

    buffer = PostgresBuffer("postgresql://user@host:5432/db", max_cases=200_000)
"""
from contextlib import contextmanager
from urllib.parse import urlsplit, urlunsplit

import psycopg

from learner.buffer import COLUMNS, DEFAULT_MAX_CASES, BufferUnavailable, DeferralBuffer, loaded_arrays

TABLE = "hybrid_impulse_cases"
# One row holding the table's row count: committers lock it first, so the bound is kept exactly
# while several processes commit (COUNT(*) would scan the table at every commit).
SIZE_TABLE = "hybrid_impulse_cases_size"
# Taken while the tables are made, so that shards starting together do not race on CREATE.
SCHEMA_LOCK = 0x4879_6272_6964  # any constant of our own

SCHEMA = (
    f"""CREATE TABLE IF NOT EXISTS {TABLE} (
        id BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
        key BYTEA NOT NULL UNIQUE,
        created DOUBLE PRECISION NOT NULL,
        scene TEXT,
        reason TEXT NOT NULL,
        model_version TEXT,
        method TEXT NOT NULL,
        feature_spec TEXT NOT NULL,
        n_features INTEGER NOT NULL,
        features BYTEA NOT NULL,
        pk BYTEA NOT NULL,
        label BYTEA NOT NULL,
        scale DOUBLE PRECISION NOT NULL,
        m_eff DOUBLE PRECISION NOT NULL,
        g_dt DOUBLE PRECISION NOT NULL,
        count INTEGER NOT NULL,
        friction DOUBLE PRECISION NOT NULL
    )""",
    f"CREATE TABLE IF NOT EXISTS {SIZE_TABLE} (one BOOLEAN PRIMARY KEY DEFAULT TRUE CHECK (one), size BIGINT NOT NULL)",
    f"INSERT INTO {SIZE_TABLE} (one, size) SELECT TRUE, COUNT(*) FROM {TABLE} ON CONFLICT DO NOTHING",
)
# The columns `_rows` gives, in its order, with the array type each travels as.
INSERTED = (("key", "bytea"), ("created", "float8"), ("scene", "text"), ("reason", "text"),
            ("model_version", "text"), ("method", "text"), ("feature_spec", "text"), ("n_features", "int4"),
            ("features", "bytea"), ("pk", "bytea"), ("label", "bytea"), ("scale", "float8"), ("m_eff", "float8"),
            ("g_dt", "float8"), ("count", "int4"), ("friction", "float8"))
# One statement per append, its rows as one array per column: its row count is what it stored.
INSERT = (f"INSERT INTO {TABLE} ({', '.join(name for name, _ in INSERTED)}) "
          f"SELECT * FROM unnest({', '.join(f'%s::{kind}[]' for _, kind in INSERTED)}) "
          "ON CONFLICT (key) DO NOTHING")


def redacted(url):
    """The URL without its password, for messages."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    host = parts.hostname or ""
    netloc = f"{parts.username or ''}:***@{host}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit(parts._replace(netloc=netloc))


class PostgresBuffer(DeferralBuffer):
    """DeferralBuffer's interface (append, submit, size, summary, load, close) on a PostgreSQL server."""

    DATABASE_ERRORS = (psycopg.Error,)

    def __init__(self, url, max_cases=DEFAULT_MAX_CASES):
        self.url = url
        self.path = redacted(url)  # where it is, for messages (no file)
        self._prepare(max_cases)
        self._db = self._open()

    def _open(self):
        try:
            db = psycopg.connect(self.url, autocommit=True, connect_timeout=10)
            # Acknowledged means committed: the server's own default must not weaken it.
            db.execute("SET synchronous_commit = on")
            with db.transaction():
                db.execute("SELECT pg_advisory_xact_lock(%s)", (SCHEMA_LOCK,))
                for statement in SCHEMA:
                    db.execute(statement)
        except psycopg.Error as exc:
            raise BufferUnavailable(f"cannot open the deferral buffer at {self.path}: {exc}") from exc
        return db

    def _connection(self):
        """The connection, opened again if the server dropped it (the lock is held)."""
        if self._db.closed or self._db.broken:
            self._db = self._open()
        return self._db

    def _write_group(self, group):
        """The group's rows and the bound in one transaction; the locked size row keeps the bound
        exact while other processes commit."""
        db = self._connection()
        with db.transaction():
            size = db.execute(f"SELECT size FROM {SIZE_TABLE} FOR UPDATE").fetchone()[0]
            for entry in group:
                columns = [list(values) for values in zip(*entry.rows)]
                entry.stored = db.execute(INSERT, columns).rowcount
                size += entry.stored
            excess = size - self.max_cases
            if excess > 0:
                size -= db.execute(f"DELETE FROM {TABLE} WHERE id IN "
                                   f"(SELECT id FROM {TABLE} ORDER BY id LIMIT %s)", (excess,)).rowcount
            db.execute(f"UPDATE {SIZE_TABLE} SET size = %s", (size,))

    @contextmanager
    def _reading(self):
        with self._lock:
            try:
                yield self._connection()
            except psycopg.Error as exc:
                raise BufferUnavailable(f"cannot read the deferral buffer at {self.path}: {exc}") from exc

    def size(self):
        with self._reading() as db:
            return db.execute(f"SELECT size FROM {SIZE_TABLE}").fetchone()[0]

    def summary(self):
        with self._reading() as db:
            size = db.execute(f"SELECT size FROM {SIZE_TABLE}").fetchone()[0]
            by_reason = dict(db.execute(f"SELECT reason, COUNT(*) FROM {TABLE} GROUP BY reason").fetchall())
            by_scene = dict(db.execute(f"SELECT COALESCE(scene, ''), COUNT(*) FROM {TABLE} "
                                       "GROUP BY scene").fetchall())
        return {"size": size, "by_reason": by_reason, "by_scene": by_scene}

    def load(self, method, feature_spec):
        with self._reading() as db:
            rows = db.execute(f"SELECT {', '.join(COLUMNS)}, n_features, features, pk, label FROM {TABLE}"
                              " WHERE method = %s AND feature_spec = %s ORDER BY id", (method, feature_spec)).fetchall()
        return loaded_arrays(rows)
