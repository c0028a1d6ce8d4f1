"""A step request's cost inside the process: the app's step route against the trivial FastAPI
handler `bench service` compares it with, called as ASGI apps in turns, with neither HTTP nor the
clients counted.

    hybrid-impulse bench request-cost                   # a hybrid bomb_stack world, {"steps": 1}
    hybrid-impulse bench request-cost --scene bomb_box --rounds 60

Each round makes `calls` step requests of each in turn (every guard and middleware of `serve`
on); the row gives the median microseconds per request of each and the trivial handler's over
ours: the per-process bar of `bench service` (>= 0.85) without the machine's noise.
"""
import asyncio
import json
import statistics
import tempfile
import time
from pathlib import Path

from service.threads import limit_blas_threads


def add_arguments(parser):
    parser.add_argument("--scene", default="bomb_stack", help="the world's scene (default bomb_stack)")
    parser.add_argument("--solver", default="hybrid", choices=["analytic", "learned", "hybrid"])
    parser.add_argument("--rounds", type=int, default=30, help="rounds of calls to each (default 30)")
    parser.add_argument("--calls", type=int, default=100, help="requests to each per round (default 100)")


async def call(app, method, path, body=b""):
    """(status, body) of one request to the ASGI app, as uvicorn would hand it over."""
    sent = []

    async def receive():
        return {"type": "http.request", "body": body, "more_body": False}

    async def send(message):
        sent.append(message)

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method, "scheme": "http",
             "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
             "headers": [(b"host", b"127.0.0.1:8000"), (b"content-type", b"application/json"),
                         (b"content-length", str(len(body)).encode())],
             "client": ("127.0.0.1", 50000), "server": ("127.0.0.1", 8000)}
    await app(scope, receive, send)
    return sent[0]["status"], b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")


async def measure(scene, solver, rounds, calls, data_dir):
    """{"ours": us, "trivial": us} per request, medians of the rounds."""
    from bench.trivial_service import app as trivial
    from service.app import create_app
    from service.settings import Settings

    app = create_app(Settings(data_dir=data_dir))
    async with app.router.lifespan_context(app):
        status, made = await call(app, "POST", "/v1/worlds", json.dumps({"scene": scene, "solver": solver}).encode())
        if status != 201:
            raise RuntimeError(f"POST /v1/worlds: {status} {made[:200]!r}")
        path = f"/v1/worlds/{json.loads(made)['world_id']}/step"
        body = b'{"steps": 1}'
        sides = {"ours": app, "trivial": trivial}
        for side in sides.values():  # warm: kernels compiled, caches filled
            for _ in range(calls):
                status, answer = await call(side, "POST", path, body)
                if status != 200:
                    raise RuntimeError(f"POST {path}: {status} {answer[:200]!r}")
        seconds = {name: [] for name in sides}
        for _ in range(rounds):
            for name, side in sides.items():
                start = time.perf_counter()
                for _ in range(calls):
                    await call(side, "POST", path, body)
                seconds[name].append((time.perf_counter() - start) / calls)
    return {name: statistics.median(values) * 1e6 for name, values in seconds.items()}


def run(args):
    limit_blas_threads(1)
    us = asyncio.run(measure(args.scene, args.solver, args.rounds, args.calls,
                             Path(tempfile.mkdtemp(prefix="hybrid-impulse-bench-"))))
    print(f"a {args.solver} {args.scene} step request ({{\"steps\": 1}}), in the process, median of {args.rounds} "
          f"rounds of {args.calls}:")
    print(f"  the service's step route  {us['ours']:8.1f} us")
    print(f"  the trivial handler       {us['trivial']:8.1f} us")
    print(f"  trivial / ours            {us['trivial'] / us['ours']:8.2f}  (bench service's bar: >= 0.85)")
    return 0
