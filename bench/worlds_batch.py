"""Worlds a user drives, saves and batches: a batch step against separate requests, and a
snapshot and its restore, on a fresh server on loopback.

    hybrid-impulse bench worlds                  # 64 bomb_box worlds; pyramid_20's snapshot
    hybrid-impulse bench worlds --worlds 16 --repeats 11

Batch: N worlds of one scene (hybrid by default), one client on one keep-alive connection. In
turns, N separate `{"steps": 1}` requests (one per world), then one batch request stepping all N
one step, JSON and msgpack; the row gives world-steps per second of each (the median of the
repeats) and the batch's throughput over the separate requests'.
Snapshot: a pyramid_20 world after 200 steps (settled: about 400 arbiters). In the engine, the
snapshot taken and written (JSON text, msgpack bytes) and read back into a new world (decoded,
checked, restored), and the same for a shard's kept record (engine/block_snapshot.py); over HTTP, GET .../snapshot and POST /v1/worlds {"snapshot"} round trips (the
restore in JSON, and in msgpack with the binary snapshot as it came).
Medians, and the documents' sizes.
"""
import json
import statistics
import tempfile
import time
from http.client import HTTPConnection, RemoteDisconnected
from pathlib import Path

import msgpack

from bench.launcher import start_server
from service.threads import limit_blas_threads

MSGPACK = "application/msgpack"


def add_arguments(parser):
    parser.add_argument("--worlds", type=int, default=64, help="worlds in the batch (default 64)")
    parser.add_argument("--scene", default="bomb_box", help="their scene (default bomb_box)")
    parser.add_argument("--solver", default="hybrid", choices=["analytic", "learned", "hybrid"])
    parser.add_argument("--repeats", type=int, default=31, help="repeats of each measurement (default 31)")
    parser.add_argument("--snapshot-scene", default="pyramid_20", help="the snapshot row's scene (default pyramid_20)")
    parser.add_argument("--out", help="also write the results here as JSON")


class _Connection:
    """Requests on one keep-alive connection (stdlib: little client-side work): raw answers."""

    def __init__(self, url):
        host, port = url.split("//", 1)[1].split(":")
        self.http = HTTPConnection(host, int(port), timeout=120)

    def call(self, method, path, payload=None, accept="application/json", send=None):
        """`send`: the body's media type (default JSON; MSGPACK packs it)."""
        if send == MSGPACK:
            body, headers = msgpack.packb(payload, use_bin_type=True), {"content-type": MSGPACK, "accept": accept}
        else:
            body = json.dumps(payload).encode() if payload is not None else b""
            headers = {"content-type": "application/json", "accept": accept}
        try:
            response, data = self._send(method, path, body, headers)
        except (RemoteDisconnected, ConnectionResetError, BrokenPipeError):
            # The server closes a keep-alive connection left idle (while the engine rows run): once more.
            self.http.close()
            response, data = self._send(method, path, body, headers)
        if response.status >= 300:
            raise RuntimeError(f"{method} {path}: {response.status} {data[:200]!r}")
        return msgpack.unpackb(data) if response.getheader("content-type", "").startswith(MSGPACK) else \
            json.loads(data) if data else None

    def _send(self, method, path, body, headers):
        self.http.request(method, path, body, headers)
        response = self.http.getresponse()
        return response, response.read()

    def close(self):
        self.http.close()


def _timed(fn):
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def batch_row(http, scene, solver, n, repeats):
    """World-steps per second of n separate step requests and of one batch, side by side, in turns."""
    ids = http.call("POST", "/v1/worlds", {"scene": scene, "solver": solver, "copies": n})["world_ids"]
    items = [{"world_id": w, "steps": 1} for w in ids]

    def separate():
        for w in ids:
            http.call("POST", f"/v1/worlds/{w}/step", {"steps": 1})

    def batch(accept):
        results = http.call("POST", "/v1/batch/step", {"items": items}, accept)["results"]
        assert all(r["status"] == 200 for r in results)

    kinds = {"separate": separate, "batch_json": lambda: batch("application/json"), "batch_msgpack": lambda: batch(MSGPACK)}
    for fn in kinds.values():  # warm: kernels compiled, connections open
        fn()
    seconds = {name: [] for name in kinds}
    for _ in range(repeats):
        for name, fn in kinds.items():
            seconds[name].append(_timed(fn))
    for w in ids:
        http.call("DELETE", f"/v1/worlds/{w}")
    row = {"scene": scene, "solver": solver, "worlds": n, "repeats": repeats}
    for name, times in seconds.items():
        row[f"{name}_ms"] = statistics.median(times) * 1e3
        row[f"{name}_world_steps_per_s"] = n / statistics.median(times)
    row["batch_over_separate"] = row["separate_ms"] / row["batch_json_ms"]
    row["batch_msgpack_over_separate"] = row["separate_ms"] / row["batch_msgpack_ms"]
    return row


def snapshot_row(http, scene, repeats, settle=200):
    """Engine and HTTP times of a snapshot and its restore, with the documents' sizes."""
    from engine import World, block_snapshot, load_scene
    from engine.snapshot import decode, encode, take, world_from

    world = World(load_scene(scene))
    world.step(settle)
    limits = {"max_bodies": 20_000, "max_arbiters": 10 ** 6}
    text = json.dumps(encode(take(world))).encode()
    packed = msgpack.packb(encode(take(world), binary=True))
    record = block_snapshot.write(world, {"solver": "analytic"})
    engine = {
        "take_write_json": lambda: json.dumps(encode(take(world))).encode(),
        "take_write_msgpack": lambda: msgpack.packb(encode(take(world), binary=True)),
        "read_restore_json": lambda: world_from(decode(json.loads(text), **limits)),
        "read_restore_msgpack": lambda: world_from(decode(msgpack.unpackb(packed), **limits)),
        "keep_record": lambda: block_snapshot.write(world, {"solver": "analytic"}),
        "read_restore_record": lambda: world_from(block_snapshot.read(record, **limits)),
    }
    created = http.call("POST", "/v1/worlds", {"scene": scene, "solver": "analytic"})
    url = f"/v1/worlds/{created['world_id']}"
    http.call("POST", f"{url}/step", {"steps": settle})
    doc = http.call("GET", f"{url}/snapshot")
    binary = http.call("GET", f"{url}/snapshot", accept=MSGPACK)
    made = []
    served = {
        "http_get_json": lambda: http.call("GET", f"{url}/snapshot"),
        "http_get_msgpack": lambda: http.call("GET", f"{url}/snapshot", accept=MSGPACK),
        "http_restore": lambda: made.append(http.call("POST", "/v1/worlds", {"snapshot": doc})["world_id"]),
        "http_restore_msgpack": lambda: made.append(http.call("POST", "/v1/worlds", {"snapshot": binary},
                                                              accept=MSGPACK, send=MSGPACK)["world_id"]),
    }
    row = {"scene": scene, "bodies": world.n_bodies, "arbiters": world.arbiter_count, "step": settle,
           "json_bytes": len(text), "msgpack_bytes": len(packed), "record_bytes": len(record), "repeats": repeats}
    for group in (engine, served):
        for fn in group.values():
            fn()
        times = {name: [] for name in group}
        for _ in range(repeats):
            for name, fn in group.items():
                times[name].append(_timed(fn))
            for world_id in made:
                http.call("DELETE", f"/v1/worlds/{world_id}")
            made.clear()
        row.update({f"{name}_ms": statistics.median(values) * 1e3 for name, values in times.items()})
    http.call("DELETE", url)
    return row


def _print(batch, snap):
    print(f"batch: {batch['worlds']} {batch['solver']} {batch['scene']} worlds, one step each, one client, "
          f"median of {batch['repeats']}")
    print(f"  {'':<26}{'ms':>9}{'world-steps/s':>16}")
    for name, label in (("separate", f"{batch['worlds']} separate requests"), ("batch_json", "one batch (JSON)"),
                        ("batch_msgpack", "one batch (msgpack)")):
        print(f"  {label:<26}{batch[name + '_ms']:>9.2f}{batch[name + '_world_steps_per_s']:>16.0f}")
    print(f"  batch throughput / separate: {batch['batch_over_separate']:.1f}x (JSON), "
          f"{batch['batch_msgpack_over_separate']:.1f}x (msgpack)")
    print(f"snapshot: {snap['scene']} at step {snap['step']} ({snap['bodies']} bodies, {snap['arbiters']} arbiters); "
          f"JSON {snap['json_bytes'] / 1024:.0f} KiB, msgpack {snap['msgpack_bytes'] / 1024:.0f} KiB, "
          f"a shard's kept record {snap['record_bytes'] / 1024:.0f} KiB; "
          f"median of {snap['repeats']}")
    for name in ("take_write_json", "take_write_msgpack", "read_restore_json", "read_restore_msgpack",
                 "keep_record", "read_restore_record",
                 "http_get_json", "http_get_msgpack", "http_restore", "http_restore_msgpack"):
        print(f"  {name:<26}{snap[name + '_ms']:>9.2f} ms")


def run(args):
    limit_blas_threads(1)
    root = Path(tempfile.mkdtemp(prefix="hybrid-impulse-bench-"))
    proc, url = start_server(root / "data", root / "server.log", "--max-worlds", str(max(256, args.worlds + 8)))
    http = _Connection(url)
    try:
        batch = batch_row(http, args.scene, args.solver, args.worlds, args.repeats)
        snap = snapshot_row(http, args.snapshot_scene, args.repeats)
    finally:
        http.close()
        proc.terminate()
        proc.wait(30)
    _print(batch, snap)
    if args.out:
        Path(args.out).write_text(json.dumps({"batch": batch, "snapshot": snap}, indent=2))
    return 0
