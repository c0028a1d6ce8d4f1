"""Worlds' latest snapshots in PostgreSQL, one row a world, for shards on machines that share no
directory: the database the deferral buffer is in (`--buffer-url`) is reachable from every node.

A write is one upsert in its own transaction, committed without waiting for the server's WAL
flush (`synchronous_commit = off`): once it returns, every other session sees it, so it outlives
the shard that wrote it; a crash of the database server itself could lose the last ones (the
buffer's cases, committed with synchronous_commit on, are never lost that way).
"""
import threading

import psycopg

TABLE = "hybrid_impulse_snapshots"
SCHEMA = f"CREATE TABLE IF NOT EXISTS {TABLE} (world_id TEXT PRIMARY KEY, payload BYTEA NOT NULL)"
SCHEMA_LOCK = 0x4879_6272_6965  # made under this advisory lock: shards start together


class PostgresSnapshots:
    def __init__(self, url):
        self.url = url
        self._lock = threading.Lock()
        self._db = self._open()

    def _open(self):
        db = psycopg.connect(self.url, autocommit=True, connect_timeout=10)
        db.execute("SET synchronous_commit = off")
        with db.transaction():
            db.execute("SELECT pg_advisory_xact_lock(%s)", (SCHEMA_LOCK,))
            db.execute(SCHEMA)
        return db

    def _connection(self):
        if self._db.closed or self._db.broken:
            self._db = self._open()
        return self._db

    def put(self, world_id, payload):
        with self._lock:
            self._connection().execute(f"INSERT INTO {TABLE} (world_id, payload) VALUES (%s, %s) ON CONFLICT "
                                       "(world_id) DO UPDATE SET payload = EXCLUDED.payload", (world_id, payload))

    def delete(self, world_id):
        with self._lock:
            self._connection().execute(f"DELETE FROM {TABLE} WHERE world_id = %s", (world_id,))

    def candidates(self, prefix):
        """{world id: [payload]} of every world whose id starts with `prefix` (a row is never torn)."""
        with self._lock:
            rows = self._connection().execute(f"SELECT world_id, payload FROM {TABLE} WHERE starts_with(world_id, %s) "
                                              "ORDER BY world_id", (prefix,)).fetchall()
        return {world_id: [bytes(payload)] for world_id, payload in rows}

    def close(self):
        with self._lock:
            self._db.close()
