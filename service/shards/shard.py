"""One shard: a Ray actor whose process serves the whole HTTP contract itself (the single process's
app, under uvicorn on a port of its own), its worlds named `<shard id>-...` and each kept as a
snapshot for failover. Requests reach it straight from the ingress, never through Ray; Ray places
it, reports its death, and carries the control calls below (docs/DESIGN.md, shards).
"""
import asyncio
import os
import threading
import time

from service.threads import limit_blas_threads

# How long a shard may take to listen once its process runs (imports, the model, the buffer).
START_S = 120.0


class Shard:
    def __init__(self, fields, shard_id, host):
        """`fields`: the ingress's settings (Settings.model_dump); `host`: the address to listen on."""
        self.fields, self.shard_id, self.host = fields, shard_id, host
        limit_blas_threads(fields.get("torch_threads", 1))
        self._server = self._loop = self._svc = None
        self.url = None

    def start(self):
        """Serve, and return `info()` once the server listens (its lifespan has opened the learner)."""
        import uvicorn

        from service.app import create_app
        from service.http_parser import http_parser
        from service.settings import Settings
        from service.snapshot_stores import open_snapshots
        from service.world_keeper import WorldKeeper

        settings = Settings(**self.fields)
        if "*" not in settings.allowed_hosts and self.host not in settings.allowed_hosts:
            # Its own address too, which GET /v1/shards gives the clients that learn the map.
            settings = settings.model_copy(update={"allowed_hosts": (*settings.allowed_hosts, self.host)})
        self.settings = settings
        app = create_app(settings, shard_id=self.shard_id, keeper=WorldKeeper(open_snapshots(settings)))
        self._app = app
        # Keep-alive far longer than the ingress keeps an idle connection: it never meets one closing.
        config = uvicorn.Config(app, host=self.host, port=0, http=http_parser(), log_level="warning",
                                access_log=False, timeout_keep_alive=600, timeout_graceful_shutdown=5)
        self._server = uvicorn.Server(config)
        self._loop = asyncio.new_event_loop()
        failed = []

        def serve():
            asyncio.set_event_loop(self._loop)
            try:
                self._loop.run_until_complete(self._server.serve())
            except BaseException as exc:  # reported by start(), which is waiting
                failed.append(exc)

        thread = self._thread = threading.Thread(target=serve, name=f"shard-{self.shard_id}-http", daemon=True)
        thread.start()
        deadline = time.monotonic() + START_S
        while not self._server.started:
            if failed or not thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"shard {self.shard_id} did not start: {failed[0] if failed else 'timed out'}")
            time.sleep(0.02)
        self._svc = app.state.service
        port = self._server.servers[0].sockets[0].getsockname()[1]
        self.url = f"http://{self.host}:{port}"
        return self.info()

    def _on_loop(self, coroutine, timeout=60.0):
        """Run `coroutine` on the server's event loop (where the worlds are touched) and wait for it."""
        return asyncio.run_coroutine_threadsafe(coroutine, self._loop).result(timeout)

    def info(self):
        """Who and where this shard is, and what it holds."""
        import ray

        async def counts():
            learner = self._svc.learner
            return len(self._svc.worlds.entries()), learner.model_version if learner is not None else None

        worlds, version = self._on_loop(counts(), timeout=10.0)
        context = ray.get_runtime_context()
        return {"shard_id": self.shard_id, "pid": os.getpid(), "node_id": context.get_node_id(),
                "node_ip": ray.util.get_node_ip_address(), "url": self.url, "worlds": worlds,
                "model_version": version}

    def adopt(self, prefixes):
        """Make the kept worlds named with each of `prefixes` (a failed shard's) again here, under
        their own ids, at their last kept state; returns how many."""
        svc = self._svc

        async def restore():
            total = 0
            for prefix in prefixes:
                restored = await svc.in_cheap_worker(svc.keeper.restore, prefix, svc.settings, svc.learner)
                for world_id, world, label, kind, version, passes in restored:
                    svc.worlds.adopt(world_id, world, label, kind, version, passes)
                total += len(restored)
            return total

        return self._on_loop(restore())

    def use_model(self, version, files):
        """New worlds here get model `version` (installed from `files` if this registry lacks it)."""
        learner = self._svc.learner
        if learner is None:
            return None
        return learner.use_version(version, files)

    def stop(self):
        """Shut the HTTP server down, its requests answered and its learner closed (the ingress is stopping)."""
        if self._server is not None:
            self._server.should_exit = True
            self._thread.join(10)
        return True
