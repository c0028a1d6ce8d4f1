"""Concurrent HTTP clients stepping worlds on loopback, and the HTTP overhead of a 100-step request.

    hybrid-impulse bench service                 # 16 clients, 20 s, hybrid bomb_stack worlds
    hybrid-impulse bench service --duration 5    # shorter
    hybrid-impulse bench service --url http://127.0.0.1:8000   # against a running server

Overhead (first, on a fresh server): a 100-step request on the 11-row pyramid against the same
100 steps on an engine World in this process with the same solver, alternated, each from step 0,
median of the repeats (METRICS.md, speed).
Load: each client owns one world and posts `{"steps": 1}` to it as fast as answers come back, on
its own keep-alive connection; requests per second, p50 and p99 latency (as the client sees
it) and errors.
"""
import asyncio
import json
import signal
import statistics
import tempfile
import time
from http.client import HTTPConnection, RemoteDisconnected
from pathlib import Path

from service.launcher import start_server
from service.threads import limit_blas_threads


def add_arguments(parser):
    parser.add_argument("--url", help="a running server (default: start one on loopback with a fresh data dir)")
    parser.add_argument("--clients", type=int, default=16, help="concurrent clients (default 16)")
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of load (default 20)")
    parser.add_argument("--scene", default="bomb_stack", help="scene of the load worlds (default bomb_stack)")
    parser.add_argument("--solver", default="hybrid", choices=["analytic", "learned", "hybrid"])
    parser.add_argument("--repeats", type=int, default=15, help="repeats of the overhead measurement (default 15)")
    parser.add_argument("--out", help="also write the results here as JSON")


# ---------------------------------------------------------------- load


class _Connection:
    """One keep-alive HTTP/1.1 connection on asyncio streams: the least client-side work per
    request, so that the numbers are the server's rather than the client library's."""

    def __init__(self, host, port):
        self.host, self.port = host, port
        self.reader = self.writer = None

    async def open(self):
        self.reader, self.writer = await asyncio.open_connection(self.host, self.port)

    async def post(self, path, body):
        self.writer.write(f"POST {path} HTTP/1.1\r\nHost: {self.host}\r\nContent-Type: application/json\r\n"
                          f"Content-Length: {len(body)}\r\n\r\n".encode() + body)
        status_line = await self.reader.readline()
        length = 0
        while (line := await self.reader.readline()) not in (b"\r\n", b""):
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value)
        await self.reader.readexactly(length)
        return int(status_line.split()[1])

    async def close(self):
        self.writer.close()
        await self.writer.wait_closed()


async def _client(conn, world_id, stop_at, latencies, errors):
    path, body = f"/v1/worlds/{world_id}/step", b'{"steps": 1}'
    while time.perf_counter() < stop_at:
        start = time.perf_counter()
        try:
            status = await conn.post(path, body)
        except (OSError, asyncio.IncompleteReadError, ValueError) as exc:  # counted, then reconnect
            status = type(exc).__name__
            await conn.close()
            await conn.open()
        latencies.append(time.perf_counter() - start)
        if status != 200:
            errors.append(status)


async def _load(url, world_ids, duration, warmup=3):
    host, port = url.split("//", 1)[1].split(":")
    conns = [_Connection(host, int(port)) for _ in world_ids]
    for conn, world_id in zip(conns, world_ids):  # connections open, first steps taken
        await conn.open()
        for _ in range(warmup):
            await conn.post(f"/v1/worlds/{world_id}/step", b'{"steps": 1}')
    latencies, errors = [], []
    start = time.perf_counter()
    await asyncio.gather(*(_client(c, w, start + duration, latencies, errors) for c, w in zip(conns, world_ids)))
    wall = time.perf_counter() - start
    for conn in conns:
        await conn.close()
    return latencies, errors, wall

def _percentile(values, q):
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q / 100 * (len(ordered) - 1))))]


# ---------------------------------------------------------------- overhead


def _direct_solver(kind, scene, data_dir):
    """The solver the server would build, built here from the same model registry."""
    if kind == "analytic":
        return None, None
    from learner.buffer import DeferralBuffer
    from learner.registry import ModelRegistry
    from learner.solvers import make_solver
    from service.learning import FLUSH_STEPS

    registry = ModelRegistry(Path(data_dir) / "models")
    buffer = DeferralBuffer(Path(tempfile.mkdtemp(prefix="bench-direct-")) / "buffer.sqlite3")
    options = {"flush_steps": FLUSH_STEPS} if kind == "hybrid" else {}
    return make_solver(kind, scene, model=registry.load(), buffer=buffer, scene_label=scene.name, **options), buffer


class _Client:
    """Blocking JSON requests on one keep-alive connection (stdlib: little client-side work)."""

    def __init__(self, url):
        host, port = url.split("//", 1)[1].split(":")
        self.http = HTTPConnection(host, int(port), timeout=60)

    def request(self, method, path, payload=None, ok=range(200, 300)):
        body = json.dumps(payload).encode() if payload is not None else b""
        try:
            response, data = self._send(method, path, body)
        except (RemoteDisconnected, ConnectionResetError, BrokenPipeError):
            # The server closes a keep-alive connection left idle (during the load phase): once more.
            self.http.close()
            response, data = self._send(method, path, body)
        if response.status not in ok:
            raise RuntimeError(f"{method} {path}: {response.status} {data[:200]!r}")
        return response, json.loads(data) if data else None

    def _send(self, method, path, body):
        self.http.request(method, path, body, {"content-type": "application/json"})
        response = self.http.getresponse()
        return response, response.read()

    def post(self, path, payload=None):
        return self.request("POST", path, payload)

    def close(self):
        self.http.close()


def _overhead(http, kind, data_dir, repeats, steps=100, scene_name="pyramid_11"):
    """Median ms of a `steps`-step request and of the same steps on a World here, each from step 0."""
    from engine import World, load_scene

    post = http.post
    response, created = post("/v1/worlds", {"scene": scene_name, "solver": kind})
    world_url = response.getheader("location")
    scene = load_scene(scene_name)
    solver, buffer = _direct_solver(kind, scene, data_dir)
    world = World(scene, solver=solver)
    world.step(steps)  # warm-up: JIT caches and model loading on both sides
    post(f"{world_url}/step", {"steps": steps})
    over_http, direct, server_side = [], [], []
    for _ in range(repeats):
        post(f"{world_url}/reset")
        start = time.perf_counter()
        _, stepped = post(f"{world_url}/step", {"steps": steps})
        over_http.append(time.perf_counter() - start)
        server_side.append(stepped["stats"]["elapsed_ms"] / 1e3)
        world.reset()
        start = time.perf_counter()
        world.step(steps)
        if hasattr(solver, "flush"):
            solver.flush()  # as the service does before it answers
        direct.append(time.perf_counter() - start)
    http.request("DELETE", world_url)
    if buffer is not None:
        buffer.close()
    return {"http_ms": statistics.median(over_http) * 1e3, "direct_ms": statistics.median(direct) * 1e3,
            "server_step_ms": statistics.median(server_side) * 1e3}


# ---------------------------------------------------------------- the command


def run(args):
    limit_blas_threads(1)
    proc = data_dir = None
    if args.url is None:
        root = Path(tempfile.mkdtemp(prefix="hybrid-impulse-bench-"))
        data_dir = root / "data"
        proc, url = start_server(data_dir, root / "server.log")
        print(f"server: {url} (data {data_dir})")
    else:
        url = args.url.rstrip("/")
    http = _Client(url)
    try:
        solver = args.solver
        _, ready = http.request("GET", "/readyz", ok=(200, 503))
        if solver != "analytic" and ready["model_version"] is None:
            print(f"note: the server has no model ({'; '.join(ready['reasons'])}); measuring solver 'analytic'")
            solver = "analytic"
        # First, while the server and its buffer are as fresh as the direct side's.
        overhead_solver = solver
        if data_dir is None and solver != "analytic":
            print("note: with --url the direct side cannot load the server's model: overhead measured with 'analytic'")
            overhead_solver = "analytic"
        print(f"overhead: 100 steps of pyramid_11 ({overhead_solver}) over HTTP against the engine in this "
              f"process, median of {args.repeats}")
        overhead = _overhead(http, overhead_solver, data_dir, args.repeats)
        overhead["solver"] = overhead_solver
        overhead["overhead"] = overhead["http_ms"] / overhead["direct_ms"] - 1
        print(f"  HTTP {overhead['http_ms']:.2f} ms, direct {overhead['direct_ms']:.2f} ms "
              f"(server's own stepping {overhead['server_step_ms']:.2f} ms): "
              f"overhead {overhead['overhead'] * 100:+.1f} %")

        world_ids = [http.post("/v1/worlds", {"scene": args.scene, "solver": solver})[1]["world_id"]
                     for _ in range(args.clients)]

        print(f"load: {args.clients} clients, one {solver} {args.scene} world each, {{\"steps\": 1}} "
              f"per request, {args.duration:g} s")
        latencies, errors, wall = asyncio.run(_load(url, world_ids, args.duration))
        for world_id in world_ids:
            http.request("DELETE", f"/v1/worlds/{world_id}")
        load = {"clients": args.clients, "scene": args.scene, "solver": solver, "duration_s": wall,
                "requests": len(latencies), "requests_per_s": len(latencies) / wall,
                "p50_ms": _percentile(latencies, 50) * 1e3, "p99_ms": _percentile(latencies, 99) * 1e3,
                "errors": len(errors), "error_kinds": sorted({str(e) for e in errors})}
        print(f"  {load['requests']} requests in {wall:.1f} s: {load['requests_per_s']:.0f} requests/s, "
              f"p50 {load['p50_ms']:.1f} ms, p99 {load['p99_ms']:.1f} ms, errors {load['errors']}")
    finally:
        http.close()
        if proc is not None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)
    if args.out:
        Path(args.out).write_text(json.dumps({"load": load, "overhead": overhead}, indent=2))
    return 0 if not errors else 1
