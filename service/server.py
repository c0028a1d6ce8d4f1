"""Start the HTTP service: `hybrid-impulse serve --host 127.0.0.1 --port 8000 --data-dir DIR`; with
`--shards N` or `--ray-address ADDRESS`, N shard processes on Ray behind one ingress (service/shards/).

Every flag can also be set by an environment variable (HYBRID_IMPULSE_PORT, ...; see
service/settings.py); HYBRID_IMPULSE_LEARNER_TOKEN protects the learner's mutating routes.
"""
import logging
import os
import sys
import tempfile

from service import settings as service_settings
from service.http_parser import http_parser
from service.threads import limit_blas_threads


def add_arguments(parser):
    service_settings.add_arguments(parser)
    parser.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    parser.add_argument("--access-log", action="store_true", help="log every request (off: it costs throughput)")


def data_dir_problem(path):
    """Why the data directory cannot hold the buffer and the models (a sentence), or None."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".tmp-probe-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        return (f"the data directory {path} is not writable ({exc.strerror or exc}); choose another with "
                "--data-dir or HYBRID_IMPULSE_DATA_DIR, or make it writable")
    return None


def run(args):
    try:
        settings = service_settings.from_args(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    # Before NumPy is imported (by the app below): BLAS reads these once, at load.
    limit_blas_threads(settings.torch_threads)
    import uvicorn

    from service.app import create_app

    problem = data_dir_problem(settings.data_dir)
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    parser = http_parser()
    print(f"hybrid-impulse: data directory {settings.data_dir}, HTTP parser {parser}", flush=True)
    if settings.sharded:  # only here is Ray imported: one process never loads it
        from service.shards import serve

        print(f"hybrid-impulse: shards on Ray ({settings.ray_address or 'a Ray of its own on this machine'})",
              flush=True)
        return serve.run(settings, args)
    if settings.host not in service_settings.LOOPBACK_HOSTS and "*" not in settings.allowed_hosts:
        print(f"hybrid-impulse: listening on {settings.host}, answering only the Host names "
              f"{', '.join(settings.allowed_hosts)} (--allowed-hosts, HYBRID_IMPULSE_ALLOWED_HOSTS)", flush=True)
    config = uvicorn.Config(create_app(settings), host=settings.host, port=settings.port, http=parser,
                            log_level=args.log_level, access_log=args.access_log, timeout_graceful_shutdown=10)
    uvicorn.Server(config).run()
    return 0
