"""`hybrid-impulse serve --shards N` (or `--ray-address ADDRESS`): Ray on this machine (small: a
CPU per shard and one for retraining, a 100 MB object store, no dashboard) or the running cluster
at ADDRESS, N shard actors spread over its nodes, and the ingress on --host and --port. Joining a
cluster without --shards serves one shard per node (docs/DESIGN.md, shards).
"""
import signal

import ray
import uvicorn

from service.middleware import BodyLimitMiddleware, RequestGuardMiddleware
from service.http_parser import http_parser
from service.shards.ingress import Ingress
from service.shards.ingress_routes import control_app
from service.shards.models import ShardedLearner, retrain_task
from service.shards.supervisor import Supervisor

OBJECT_STORE_BYTES = 100 * 1024 * 1024  # control calls and model files only: requests never cross Ray


def start_ray(settings):
    """Connect to the cluster at settings.ray_address, or start a small one here; the shard count."""
    if settings.ray_address is not None:
        ray.init(address=settings.ray_address, namespace="hybrid-impulse", log_to_driver=False)
        return settings.shards or max(1, sum(1 for node in ray.nodes() if node["Alive"]))
    # address="local": a Ray of its own even where another runs on this machine (ray start, a test's).
    ray.init(address="local", num_cpus=settings.shards + 1, object_store_memory=OBJECT_STORE_BYTES,
             include_dashboard=False, namespace="hybrid-impulse", log_to_driver=False)
    return settings.shards


def shard_host(settings):
    """Where shards listen: loopback when Ray is this machine's own, else the node's address (the
    ingress on another node must reach it)."""
    return "127.0.0.1" if settings.ray_address is None else ray.util.get_node_ip_address()


def guarded(app, settings):
    """The single process's guards around the ingress (body limit, Host, origin, JSON-only), so
    what it refuses it refuses before any shard is asked; the shards apply them again."""
    return BodyLimitMiddleware(RequestGuardMiddleware(app, allowed_hosts=settings.allowed_hosts),
                               max_bytes=settings.max_body_bytes, drain_bytes=settings.max_drain_bytes)


def build(settings, host, task=retrain_task):
    """(the ingress's ASGI app, guarded; its supervisor, not started) once Ray runs."""
    learner = ShardedLearner(settings, task=task)
    supervisor = Supervisor(settings, settings.shards, host, models=learner)
    learner.supervisor = supervisor
    ingress = Ingress(supervisor, None)
    ingress.control = control_app(settings, supervisor, learner, ingress)
    return guarded(ingress, settings), supervisor


def run(settings, args):
    """Serve until SIGTERM or Ctrl-C; the shards and this machine's Ray go with the ingress."""
    settings = settings.model_copy(update={"shards": start_ray(settings)})
    if settings.buffer_url is None:
        print(f"hybrid-impulse: the shards share the SQLite buffer and keep their worlds' snapshots in "
              f"{settings.data_dir}: every node must see that directory, and their buffer commits take turns; "
              "--buffer-url postgresql://... puts both in PostgreSQL", flush=True)
    try:
        app, supervisor = build(settings, shard_host(settings))
        supervisor.start()
        for handle in supervisor.live():
            print(f"hybrid-impulse: shard {handle.shard_id} (pid {handle.pid}, node {handle.node_ip}) at {handle.url}",
                  flush=True)
        config = uvicorn.Config(app, host=settings.host, port=settings.port, http=http_parser(),
                                log_level=args.log_level, access_log=args.access_log, timeout_graceful_shutdown=10)
        # uvicorn answers SIGTERM and SIGINT by shutting down, then raises the signal again under
        # the handler before it (Ray's exits at once): this one lets the shards stop first.
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: None)
        try:
            uvicorn.Server(config).run()
        finally:
            supervisor.stop()
    finally:
        ray.shutdown()
    return 0
