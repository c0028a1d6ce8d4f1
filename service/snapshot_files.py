"""Worlds' latest snapshots as files under one directory, where every shard on the machine (or on
machines sharing the directory) can read them: `<world id>.0` and `<world id>.1`, written in turn.

Each write overwrites the older of a world's two files in place (one pwrite: a few microseconds,
where creating and renaming a file costs some 200 on this machine's ext4), under a header with a
sequence number, so a write cut off by a killed process leaves the other file, the one before,
whole. The payload carries its own checksum (the snapshot document's), which a reader checks, so
a torn write is never read as a world. No fsync: the files outlive a killed shard, not a machine
that loses power (whose worlds lived in memory anyway).
"""
import os
import struct
import threading
from pathlib import Path

MAGIC = b"HIS1"
HEADER = struct.Struct("<4sQQ")  # magic, sequence number, payload length


class FileSnapshots:
    def __init__(self, directory):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._next = {}  # world id -> (the half to write next, its sequence number)
        self._read_back = {}  # world id -> [(seq, half)] `candidates` last gave, newest first
        self._lock = threading.Lock()  # the table above (keep runs on the loop, restore on a thread)

    def _path(self, world_id, half):
        return self.directory / f"{world_id}.{half}"

    def put(self, world_id, payload):
        """Replace the world's older file with `payload`; on return it outlives this process."""
        with self._lock:
            half, seq = self._next.get(world_id) or self._learn(world_id)
            self._next[world_id] = (1 - half, seq + 1)
        fd = os.open(self._path(world_id, half), os.O_WRONLY | os.O_CREAT, 0o644)
        try:
            os.pwrite(fd, HEADER.pack(MAGIC, seq, len(payload)) + payload, 0)
        finally:
            os.close(fd)

    def delete(self, world_id):
        with self._lock:
            self._next.pop(world_id, None)
        for half in (0, 1):
            self._path(world_id, half).unlink(missing_ok=True)

    def candidates(self, prefix):
        """{world id: [payload, ...]} of every world whose id starts with `prefix`, newest first (a
        reader takes the first whose checksum holds, and says which with `settle`)."""
        names = {path.name.rpartition(".")[0] for path in self.directory.glob(f"{prefix}*.[01]")}
        out = {}
        for world_id in sorted(names):
            records = [record for half in (0, 1) if (record := self._read(world_id, half)) is not None]
            records.sort(key=lambda r: r[0], reverse=True)
            with self._lock:
                self._next[world_id] = self._after(records)
                self._read_back[world_id] = [(seq, half) for seq, half, _ in records]
            if records:
                out[world_id] = [payload for _, _, payload in records]
        return out

    def settle(self, world_id, index):
        """The reader took `candidates`' payload `index` of this world: the next write goes over
        the other file (a torn newer one, if that is why), never over the one it took."""
        with self._lock:
            records = self._read_back.pop(world_id, None)
            if records:
                self._next[world_id] = (1 - records[index][1], records[0][0] + 1)

    def _learn(self, world_id):
        """Where a world this process has not written goes next (after what is on disk, if any)."""
        return self._after([r for half in (0, 1) if (r := self._read(world_id, half)) is not None])

    @staticmethod
    def _after(records):
        """(half, seq) after `records` [(seq, half, payload)]: the older half, one past the newest seq."""
        if not records:
            return 0, 1
        newest = max(records, key=lambda r: r[0])
        return 1 - newest[1], newest[0] + 1

    def _read(self, world_id, half):
        """(seq, half, payload) of one file, or None if it is missing or its header is not whole."""
        try:
            data = self._path(world_id, half).read_bytes()
        except FileNotFoundError:
            return None
        if len(data) < HEADER.size:
            return None
        magic, seq, length = HEADER.unpack_from(data)
        if magic != MAGIC or HEADER.size + length > len(data):
            return None
        return seq, half, data[HEADER.size:HEADER.size + length]

    def close(self):
        pass
