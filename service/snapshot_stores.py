"""Where a shard keeps its worlds' snapshots: in the PostgreSQL database of `--buffer-url` when
there is one (every node reaches it), else as files in the data directory (one machine, or
machines that share it)."""
from service.snapshot_files import FileSnapshots


def open_snapshots(settings):
    if settings.buffer_url is not None:
        from service.snapshot_pg import PostgresSnapshots  # psycopg only where a URL asks for it

        return PostgresSnapshots(settings.buffer_url)
    return FileSnapshots(settings.data_dir / "snapshots")
