"""Concurrent HTTP clients stepping worlds on loopback, and the HTTP overhead of a 100-step request.

    hybrid-impulse bench service                 # 16 clients, 20 s, hybrid bomb_stack worlds
    hybrid-impulse bench service --duration 5    # shorter
    hybrid-impulse bench service --url http://127.0.0.1:8000   # against a running server
    hybrid-impulse bench service --shards 2      # beside 2 shards and a trivial handler (service_side_by_side)

Overhead (first, on a fresh server): a 100-step request on the 11-row pyramid against the same
100 steps on an engine World in this process with the same solver, interleaved (taking turns to
go first), each from step 0: the ratio of the medians, the quartiles of the per-repeat ratio as
its spread, the server's own stepping time apart from the HTTP path, and a `GET /healthz` round
trip as the floor any request pays.
Load: each client owns one world and posts `{"steps": 1}` to it as fast as answers come back, on
its own keep-alive connection; requests per second, p50 and p99 latency (as the client sees
it) and errors.
Mixed load: the same 16 clients while 2 more run maximal admitted steps (a 40-row pyramid at 100
iterations, `{"steps": max_steps}`, each request running into the per-request work budget) and
one more polls `GET /healthz`; once on a fresh server with 1 step worker, once with 2, side by
side: p99 of the small steps and of /healthz, small requests per second and heavy steps per second.
"""
import asyncio
import json
import re
import signal
import statistics
import tempfile
import time
from http.client import HTTPConnection, RemoteDisconnected
from pathlib import Path

from bench.launcher import start_server
from service.threads import limit_blas_threads


def add_arguments(parser):
    parser.add_argument("--url", help="a running server (default: start one on loopback with a fresh data dir)")
    parser.add_argument("--clients", type=int, default=16, help="concurrent clients (default 16)")
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of load (default 20)")
    parser.add_argument("--scene", default="bomb_stack", help="scene of the load worlds (default bomb_stack)")
    parser.add_argument("--solver", default="hybrid", choices=["analytic", "learned", "hybrid"])
    parser.add_argument("--repeats", type=int, default=41, help="repeats of the overhead measurement (default 41)")
    parser.add_argument("--server-args", default="", help="extra `serve` flags for the server the bench starts")
    parser.add_argument("--mixed-workers", default="1,2",
                        help="step-worker counts of the mixed-load row, one fresh server each (default 1,2; "
                             "empty: skip the row)")
    parser.add_argument("--shards", type=int, default=0,
                        help="N > 0: the single process, `serve --shards N` and a trivial FastAPI handler side by "
                             "side, loaded in turns (bench/service_side_by_side.py; default 0: the single process)")
    parser.add_argument("--shard-args", default="",
                        help="with --shards: extra `serve` flags for the sharded server only (say "
                             "`--buffer-url postgresql://...`: shards sharing one SQLite file take turns to commit)")
    parser.add_argument("--pin", action="store_true",
                        help="with --shards: the single process on one core, each shard on one of its own")
    parser.add_argument("--rounds", type=int, default=3, help="with --shards: turns per server (default 3)")
    parser.add_argument("--steps", type=int, default=1, help="with --shards: steps a request (default 1)")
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
        status, _ = await self.request("POST", path, body)
        return status

    async def request(self, method, path, body=b""):
        """(status, body bytes) of one request on the connection."""
        self.writer.write(f"{method} {path} HTTP/1.1\r\nHost: {self.host}\r\nContent-Type: application/json\r\n"
                          f"Content-Length: {len(body)}\r\n\r\n".encode() + body)
        status_line = await self.reader.readline()
        length = 0
        while (line := await self.reader.readline()) not in (b"\r\n", b""):
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value)
        data = await self.reader.readexactly(length)
        return int(status_line.split()[1]), data

    async def close(self):
        self.writer.close()
        await self.writer.wait_closed()


async def _client(conn, world_id, stop_at, latencies, errors, body=b'{"steps": 1}'):
    path = f"/v1/worlds/{world_id}/step"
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


async def _load(url, world_ids, duration, warmup=3, body=b'{"steps": 1}'):
    """`url`: the server, or one URL per world (a client that goes straight to each world's shard)."""
    urls = url if isinstance(url, list) else [url] * len(world_ids)
    conns = [_Connection(host, int(port)) for host, port in (u.split("//", 1)[1].split(":") for u in urls)]
    for conn, world_id in zip(conns, world_ids):  # connections open, first steps taken
        await conn.open()
        for _ in range(warmup):
            await conn.post(f"/v1/worlds/{world_id}/step", body)
    latencies, errors = [], []
    start = time.perf_counter()
    await asyncio.gather(*(_client(c, w, start + duration, latencies, errors, body) for c, w in zip(conns, world_ids)))
    wall = time.perf_counter() - start
    for conn in conns:
        await conn.close()
    return latencies, errors, wall

# ---------------------------------------------------------------- mixed load


def heavy_spec():
    """The maximal admitted step of the mixed row: a 40-row pyramid at the most iterations a
    scene may ask for (about 1400 touching pairs x 100 passes a step once it has settled)."""
    from engine.catalog import scene_dict

    spec = scene_dict("pyramid_40")
    spec["iterations"] = 100
    return spec


async def _heavy_client(conn, world_id, steps, stop_at, done):
    body = json.dumps({"steps": steps}).encode()
    while time.perf_counter() < stop_at:
        status, data = await conn.request("POST", f"/v1/worlds/{world_id}/step", body)
        if status == 200 and time.perf_counter() <= stop_at + 60:
            done.append(json.loads(data)["stats"]["steps"])


async def _healthz_client(conn, stop_at, latencies):
    while time.perf_counter() < stop_at:
        start = time.perf_counter()
        await conn.request("GET", "/healthz")
        latencies.append(time.perf_counter() - start)
        await asyncio.sleep(0.01)


async def _mixed(url, small_ids, heavy_ids, max_steps, duration):
    host, port = url.split("//", 1)[1].split(":")
    small = [_Connection(host, int(port)) for _ in small_ids]
    heavy = [_Connection(host, int(port)) for _ in heavy_ids]
    probe = _Connection(host, int(port))
    for conn in (*small, *heavy, probe):
        await conn.open()
    for conn, world_id in zip(small, small_ids):
        await conn.post(f"/v1/worlds/{world_id}/step", b'{"steps": 1}')
    latencies, errors, heavy_steps, healthz = [], [], [], []
    start = time.perf_counter()
    stop_at = start + duration
    heavy_tasks = [asyncio.ensure_future(_heavy_client(c, w, max_steps, stop_at, heavy_steps))
                   for c, w in zip(heavy, heavy_ids)]
    await asyncio.gather(*(_client(c, w, stop_at, latencies, errors) for c, w in zip(small, small_ids)),
                         _healthz_client(probe, stop_at, healthz))
    wall = time.perf_counter() - start
    await asyncio.gather(*heavy_tasks)  # the heavy requests in flight finish (within their budget)
    heavy_wall = time.perf_counter() - start
    for conn in (*small, *heavy, probe):
        await conn.close()
    return {"requests": len(latencies), "requests_per_s": len(latencies) / wall,
            "small_p50_ms": _percentile(latencies, 50) * 1e3, "small_p99_ms": _percentile(latencies, 99) * 1e3,
            "healthz_p99_ms": _percentile(healthz, 99) * 1e3, "healthz_max_ms": max(healthz) * 1e3,
            "heavy_requests": len(heavy_steps), "heavy_steps_per_s": sum(heavy_steps) / heavy_wall,
            "errors": len(errors), "error_kinds": sorted({str(e) for e in errors}), "duration_s": wall}


def mixed_row(workers, clients, scene, solver, duration, heavy_clients=2):
    """The mixed load on a fresh server with `workers` step workers."""
    root = Path(tempfile.mkdtemp(prefix="hybrid-impulse-bench-mixed-"))
    proc, url = start_server(root / "data", root / "server.log", "--step-workers", str(workers))
    http = _Client(url)
    try:
        _, ready = http.request("GET", "/readyz", ok=(200, 503))
        kind = solver if ready["model_version"] is not None else "analytic"
        small_ids = [http.post("/v1/worlds", {"scene": scene, "solver": kind})[1]["world_id"] for _ in range(clients)]
        heavy_ids = [http.post("/v1/worlds", {"spec": heavy_spec(), "solver": "analytic"})[1]["world_id"]
                     for _ in range(heavy_clients)]
        max_steps = 10_000
        row = asyncio.run(_mixed(url, small_ids, heavy_ids, max_steps, duration))
        row.update(step_workers=workers, clients=clients, heavy_clients=heavy_clients, scene=scene, solver=kind)
        return row
    finally:
        http.close()
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)


def _print_mixed(rows):
    print(f"  {'step workers':>12} {'small req/s':>11} {'small p50':>10} {'small p99':>10} {'healthz p99':>12} "
          f"{'healthz max':>12} {'heavy steps/s':>14} {'errors':>7}")
    for r in rows:
        print(f"  {r['step_workers']:>12} {r['requests_per_s']:>11.0f} {r['small_p50_ms']:>8.1f}ms "
              f"{r['small_p99_ms']:>8.1f}ms {r['healthz_p99_ms']:>10.1f}ms {r['healthz_max_ms']:>10.1f}ms "
              f"{r['heavy_steps_per_s']:>14.0f} {r['errors']:>7}")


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
    from learner.factory import make_solver

    registry = ModelRegistry(Path(data_dir) / "models")
    buffer = DeferralBuffer(Path(tempfile.mkdtemp(prefix="bench-direct-")) / "buffer.sqlite3")
    return make_solver(kind, scene, model=registry.load(), buffer=buffer, scene_label=scene.name), buffer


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


def _quartiles(values):
    """(25th, 50th, 75th percentile)."""
    q = statistics.quantiles(values, n=4, method="inclusive") if len(values) > 1 else [values[0]] * 3
    return q[0], q[1], q[2]


def _overhead(http, kind, data_dir, repeats, steps=100, scene_name="pyramid_11"):
    """A `steps`-step request against the same steps on a World here, each from step 0.

    Interleaved, the two sides taking turns to go first, so that load from elsewhere on the
    machine falls on both alike; medians over the repeats, with quartiles for the spread. A
    `GET /healthz` round trip in each repeat shows the floor: what any request costs.
    """
    from engine import World, load_scene

    post = http.post
    response, created = post("/v1/worlds", {"scene": scene_name, "solver": kind})
    world_url = response.getheader("location")
    scene = load_scene(scene_name)
    solver, buffer = _direct_solver(kind, scene, data_dir)
    world = World(scene, solver=solver)
    for _ in range(2):  # warm-up: JIT caches and model loading on both sides
        world.reset()
        world.step(steps)
        post(f"{world_url}/reset")
        post(f"{world_url}/step", {"steps": steps})

    def over_http():
        post(f"{world_url}/reset")
        start = time.perf_counter()
        _, stepped = post(f"{world_url}/step", {"steps": steps})
        return time.perf_counter() - start, stepped["stats"]["elapsed_ms"] / 1e3

    def direct():
        world.reset()
        start = time.perf_counter()
        world.step(steps)
        if hasattr(solver, "flush"):
            solver.flush()  # as the service does before it answers
        return time.perf_counter() - start

    http_s, server_s, direct_s, floor_s = [], [], [], []
    for i in range(repeats):
        if i % 2:
            direct_s.append(direct())
            h, e = over_http()
        else:
            h, e = over_http()
            direct_s.append(direct())
        http_s.append(h)
        server_s.append(e)
        start = time.perf_counter()
        http.request("GET", "/healthz")
        floor_s.append(time.perf_counter() - start)
    http.request("DELETE", world_url)
    if buffer is not None:
        buffer.close()

    def ms(values):
        return statistics.median(values) * 1e3

    ratios = [h / d - 1 for h, d in zip(http_s, direct_s)]
    return {
        "steps": steps, "scene": scene_name, "repeats": repeats,
        "http_ms": ms(http_s), "direct_ms": ms(direct_s), "server_step_ms": ms(server_s),
        "healthz_ms": ms(floor_s),
        "overhead": ms(http_s) / ms(direct_s) - 1,
        "pair_overhead_quartiles": _quartiles(ratios),
        "http_ms_quartiles": [x * 1e3 for x in _quartiles(http_s)],
        "direct_ms_quartiles": [x * 1e3 for x in _quartiles(direct_s)],
        # What the stepping alone costs in the server's process, and what the HTTP path adds to it.
        "server_step_vs_direct": ms(server_s) / ms(direct_s) - 1,
        "http_path_ms": statistics.median([h - e for h, e in zip(http_s, server_s)]) * 1e3,
    }


def _print_overhead(o):
    (h25, _, h75), (d25, _, d75) = o["http_ms_quartiles"], o["direct_ms_quartiles"]
    p25, p50, p75 = (x * 100 for x in o["pair_overhead_quartiles"])
    print(f"  HTTP {o['http_ms']:.2f} ms (quartiles {h25:.2f}-{h75:.2f}), direct {o['direct_ms']:.2f} ms "
          f"({d25:.2f}-{d75:.2f}): overhead {o['overhead'] * 100:+.1f} %")
    print(f"  spread: per-repeat overhead quartiles {p25:+.1f} / {p50:+.1f} / {p75:+.1f} %")
    print(f"  of which: the server's own stepping {o['server_step_ms']:.2f} ms "
          f"({o['server_step_vs_direct'] * 100:+.1f} % against direct), the HTTP path around it "
          f"{o['http_path_ms']:.2f} ms; the floor, a GET /healthz round trip, {o['healthz_ms']:.2f} ms "
          f"({o['healthz_ms'] / o['direct_ms'] * 100:.1f} % of direct)")


# ---------------------------------------------------------------- the command


def run(args):
    limit_blas_threads(1)
    if args.shards > 0:
        from bench.service_side_by_side import run as side_by_side

        return side_by_side(args)
    proc = data_dir = None
    if args.url is None:
        root = Path(tempfile.mkdtemp(prefix="hybrid-impulse-bench-"))
        data_dir = root / "data"
        proc, url = start_server(data_dir, root / "server.log", *args.server_args.split())
        parser = re.search(r"HTTP parser (\w+)", (root / "server.log").read_text())
        print(f"server: {url} (data {data_dir}; HTTP parser {parser.group(1) if parser else 'unknown'})")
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
              f"process, interleaved, median of {args.repeats}")
        overhead = _overhead(http, overhead_solver, data_dir, args.repeats)
        overhead["solver"] = overhead_solver
        _print_overhead(overhead)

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
    mixed = []
    workers = [int(w) for w in args.mixed_workers.split(",") if w.strip()]
    if workers and args.url is None:
        print(f"mixed load: {args.clients} clients stepping {args.scene} ({{\"steps\": 1}}) while 2 clients run "
              f"maximal steps (pyramid_40 at 100 iterations, {{\"steps\": 10000}}, cut at the work budget) and "
              f"one polls /healthz, {args.duration:g} s, a fresh server per row")
        mixed = [mixed_row(w, args.clients, args.scene, args.solver, args.duration) for w in workers]
        _print_mixed(mixed)
    if args.out:
        Path(args.out).write_text(json.dumps({"load": load, "overhead": overhead, "mixed": mixed}, indent=2))
    return 0 if not errors and not any(r["errors"] for r in mixed) else 1
