"""`bench service --shards N`: the same clients against the single process (`serve`), N shards on Ray
behind the ingress (`serve --shards N`) and a trivial FastAPI sync POST handler
(bench/trivial_service.py), all three running at once and loaded in turns, so that a slow spell
of a shared machine falls on every side alike.

Each round loads each server once (the order rotating), `clients` clients, one world each,
posting `{"steps": K}` on their own keep-alive connections for `duration` seconds; a fourth row
sends the sharded worlds' requests straight to each world's shard, as a client that learned the
map from GET /v1/shards would (the ingress out of the path: another design, measured beside the
proxy). A row gives the median of its rounds' requests/s, p50 and p99 of every latency it saw, and its 5xx count;
the verdicts are issue 31's bars: N shards >= 0.8x the single process's requests/s with p99 <=
1.5x and no 5xx; the single process >= 0.85x the trivial handler's requests/s. With `--pin`
(the scaling row: say `--scene pyramid_20 --steps 10 --solver analytic`), the single process runs
on one core and each shard on one of its own, so N shards against one process is their scaling.
"""
import asyncio
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.launcher import LISTENING, ROOT, start_server
from bench.service_load import _Client, _load, _percentile

SHARD_SPEED_BAR = 0.8  # N shards' requests/s against the single process's, at least
SHARD_P99_BAR = 1.5  # N shards' p99 against the single process's, at most
TRIVIAL_BAR = 0.85  # the single process's requests/s against the trivial handler's, at least


def start_trivial(log_path, timeout_s=60):
    """(process, base URL) of the trivial handler under uvicorn with the parser `serve` uses."""
    with open(log_path, "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "bench.trivial_service:app", "--host", "127.0.0.1",
                                 "--port", "0", "--http", "httptools", "--no-access-log"],
                                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        found = LISTENING.search(Path(log_path).read_text())
        if found:
            return proc, found.group(1)
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError(f"the trivial handler did not start:\n{Path(log_path).read_text()[-2000:]}")


def _worlds(url, clients, scene, solver):
    """`clients` new worlds on the server at `url` (analytic if it has no model)."""
    http = _Client(url)
    try:
        _, ready = http.request("GET", "/readyz", ok=(200, 503))
        kind = solver if ready["model_version"] is not None else "analytic"
        return [http.post("/v1/worlds", {"scene": scene, "solver": kind})[1]["world_id"] for _ in range(clients)], kind
    finally:
        http.close()


def pin(pid, cpu):
    """Every thread of process `pid` onto core `cpu` (taskset -a), as the scaling row runs them."""
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            os.sched_setaffinity(int(task.name), {cpu})
        except OSError:
            pass  # a thread that ended meanwhile


def _pin_servers(procs, shards):
    """The single process on core 0, shard i on core i (mod the cores); the ingress and the clients
    go where the scheduler puts them. [(what, pid, core)]"""
    cores = sorted(os.sched_getaffinity(0))
    single = procs["single"][0].pid
    pin(single, cores[0])
    pinned = [("single", single, cores[0])]
    http = _Client(procs[f"shards={shards}"][1])
    try:
        listed = http.request("GET", "/v1/shards")[1]["shards"]
    finally:
        http.close()
    for i, shard in enumerate(listed):
        pin(shard["pid"], cores[i % len(cores)])
        pinned.append((shard["shard_id"], shard["pid"], cores[i % len(cores)]))
    return pinned


def _shard_urls(url, world_ids):
    """Each world's shard's own URL, from the ingress's GET /v1/shards (the map a client may learn)."""
    http = _Client(url)
    try:
        listed = http.request("GET", "/v1/shards")[1]["shards"]
    finally:
        http.close()
    by_prefix = {prefix: shard["url"] for shard in listed for prefix in shard["prefixes"]}
    return [by_prefix[world_id.split("-", 1)[0] + "-"] for world_id in world_ids]


def _round(url, world_ids, duration, steps):
    latencies, errors, wall = asyncio.run(_load(url, world_ids, duration, body=json.dumps({"steps": steps}).encode()))
    server_errors = [e for e in errors if not isinstance(e, int) or e >= 500]
    return {"requests_per_s": len(latencies) / wall, "latencies": latencies, "errors": len(errors),
            "server_errors": len(server_errors), "error_kinds": sorted({str(e) for e in errors})}


def _row(name, rounds):
    latencies = [x for r in rounds for x in r["latencies"]]
    return {"server": name, "rounds_requests_per_s": [r["requests_per_s"] for r in rounds],
            "requests_per_s": statistics.median(r["requests_per_s"] for r in rounds),
            "p50_ms": _percentile(latencies, 50) * 1e3, "p99_ms": _percentile(latencies, 99) * 1e3,
            "requests": len(latencies), "errors": sum(r["errors"] for r in rounds),
            "server_errors": sum(r["server_errors"] for r in rounds),
            "error_kinds": sorted({k for r in rounds for k in r["error_kinds"]})}


def verdicts(rows, shards):
    """[(bar, measured, met)] of issue 31's bars from the rows, for the ingress and the direct clients."""
    single, trivial = rows["single"], rows["trivial"]
    bars = []
    for name in (f"shards={shards}", f"shards={shards} direct"):
        sharded = rows[name]
        speed = sharded["requests_per_s"] / single["requests_per_s"]
        p99 = sharded["p99_ms"] / single["p99_ms"]
        bars += [(f"{name} requests/s >= {SHARD_SPEED_BAR}x single", f"{speed:.2f}x", speed >= SHARD_SPEED_BAR),
                 (f"{name} p99 <= {SHARD_P99_BAR}x single", f"{p99:.2f}x", p99 <= SHARD_P99_BAR),
                 (f"{name} 5xx == 0", str(sharded["server_errors"]), sharded["server_errors"] == 0)]
    floor = single["requests_per_s"] / trivial["requests_per_s"]
    return bars + [(f"single requests/s >= {TRIVIAL_BAR}x trivial", f"{floor:.2f}x", floor >= TRIVIAL_BAR)]


def run(args):
    """Start the three servers, load them in rotating turns, print the rows and the bars."""
    root = Path(tempfile.mkdtemp(prefix="hybrid-impulse-bench-shards-"))
    extra = args.server_args.split()
    procs = {}
    try:
        procs["single"] = start_server(root / "single", root / "single.log", *extra)
        procs[f"shards={args.shards}"] = start_server(root / "sharded", root / "sharded.log", "--shards",
                                                      str(args.shards), *extra, *args.shard_args.split(),
                                                      timeout_s=240)
        procs["trivial"] = start_trivial(root / "trivial.log")
        if args.pin:
            for what, pid, core in _pin_servers(procs, args.shards):
                print(f"pinned: {what} (pid {pid}) to core {core}")
        targets, kind = {}, args.solver
        for name, (_, url) in procs.items():
            if name == "trivial":
                targets[name] = (url, [f"w{i}" for i in range(args.clients)])
            else:
                world_ids, kind = _worlds(url, args.clients, args.scene, args.solver)  # the same on both
                targets[name] = (url, world_ids)
            if name.startswith("shards"):  # the same worlds, each client straight to its world's shard
                targets[f"{name} direct"] = (_shard_urls(url, world_ids), world_ids)
        print(f"side by side: {args.clients} clients, one {kind} {args.scene} world each, "
              f"{{\"steps\": {args.steps}}} a request, {args.rounds} rounds of {args.duration:g} s per server, "
              f"the order rotating (logs in {root})")
        names = list(targets)
        measured = {name: [] for name in names}
        for r in range(args.rounds):
            for name in names[r % len(names):] + names[:r % len(names)]:
                url, world_ids = targets[name]
                measured[name].append(_round(url, world_ids, args.duration, args.steps))
                print(f"  round {r + 1} {name:<17} {measured[name][-1]['requests_per_s']:>7.0f} requests/s", flush=True)
        rows = {name: _row(name, rounds) for name, rounds in measured.items()}
    finally:
        for proc, _ in procs.values():
            proc.send_signal(signal.SIGTERM)
        for proc, _ in procs.values():
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
    width = max(22, *(len(row["rounds_requests_per_s"]) * 5 + 2 for row in rows.values()))
    print(f"  {'server':<18}{'requests/s':>11}{'rounds':>{width}}{'p50':>9}{'p99':>9}{'5xx':>6}{'errors':>8}")
    for row in rows.values():
        spread = "/".join(f"{x:.0f}" for x in row["rounds_requests_per_s"])
        print(f"  {row['server']:<18}{row['requests_per_s']:>11.0f}{spread:>{width}}{row['p50_ms']:>7.1f}ms"
              f"{row['p99_ms']:>7.1f}ms{row['server_errors']:>6}{row['errors']:>8}")
    bars = verdicts(rows, args.shards)
    for bar, value, met in bars:
        print(f"  {bar:<46}{value:>8}  {'met' if met else 'NOT met'}")
    if args.out:
        Path(args.out).write_text(json.dumps({"rows": rows, "bars": bars, "steps": args.steps, "scene": args.scene,
                                              "clients": args.clients, "duration_s": args.duration}, indent=2))
    return 0 if all(row["server_errors"] == 0 for row in rows.values()) else 1
