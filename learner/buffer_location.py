"""Which deferral buffer a location names: a `postgresql://` URL (learner/buffer_pg.py, shared by
processes and machines) or a SQLite file (learner/buffer.py, the default for one process)."""
from pathlib import Path

URL_SCHEMES = ("postgresql://", "postgres://")


def is_database_url(location):
    return isinstance(location, str) and location.startswith(URL_SCHEMES)


def open_buffer(location, max_cases):
    """The buffer at `location` (a PostgreSQL URL, or a SQLite file's path); BufferUnavailable
    (an OSError) if it cannot be opened."""
    if is_database_url(location):
        from learner.buffer_pg import PostgresBuffer  # psycopg only where a URL asks for it

        return PostgresBuffer(location, max_cases=max_cases)
    from learner.buffer import DeferralBuffer

    return DeferralBuffer(Path(location), max_cases=max_cases)
