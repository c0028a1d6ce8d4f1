"""The ingress: one HTTP address for N shards. A request for a world goes, as it came, to the shard
its id names (`s1-...` -> shard s1, or whichever took in s1's worlds), on a kept connection, and
its answer comes back as the shard wrote it; a new world goes to the shard with the fewest. The
listing, a batch spanning shards, /readyz and /metrics are asked of every shard and merged; the
learner's routes, /v1/shards and /healthz are the ingress's own (service/shards/ingress_routes.py).
Requests never cross Ray (docs/DESIGN.md, shards).

    uvicorn's view:  BodyLimit -> RequestGuard -> Ingress -> a shard's HTTP server | the control app
"""
import asyncio
import json
import logging
import time

from service.errors import error_content, parse_json_body
from service.shards import batch_split
from service.shards.forward import ShardFailed, ShardUnreachable

log = logging.getLogger("hybrid_impulse.service")

# How long a request for a lost shard's world waits for the world to come back elsewhere.
FAILOVER_WAIT_S = 15.0
# Routes the ingress answers itself (the control app).
CONTROL_PATHS = frozenset({"/v1/shards", "/healthz", "/readyz", "/metrics"})
WORLDS = "/v1/worlds"
WORLD_PREFIX = "/v1/worlds/"


def target_of(scope):
    query = scope.get("query_string") or b""
    path = scope.get("raw_path") or scope["path"].encode()
    return path + b"?" + query if query else path


async def read_body(receive):
    chunks = []
    while True:
        message = await receive()
        if message["type"] != "http.request":
            raise ConnectionError("the client went away")
        chunks.append(message.get("body", b""))
        if not message.get("more_body", False):
            return b"".join(chunks)


async def send_answer(send, status, headers, body):
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


async def send_json(send, status, content, extra_headers=()):
    body = json.dumps(content).encode()
    await send_answer(send, status, [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body)),
                                     *extra_headers], body)


def shard_lost(code, detail, world_id=None):
    """A 503 body for a request whose shard is gone (its worlds come back on another)."""
    return error_content(code, detail, "world_id" if world_id else None,
                         extra={"world_id": world_id} if world_id else None)


class Ingress:
    def __init__(self, supervisor, control):
        self.supervisor = supervisor
        self.control = control  # the FastAPI app of the ingress's own routes (and the learner's)
        self.forwarded = 0
        self.shard_failures = 0

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.control(scope, receive, send)  # lifespan: the control app's
        path = scope["path"]
        if path in CONTROL_PATHS or path.startswith("/v1/learner"):
            return await self.control(scope, receive, send)
        method = scope["method"]
        try:
            body = await read_body(receive)
        except ConnectionError:
            return
        if path.startswith(WORLD_PREFIX):
            world_id = path[len(WORLD_PREFIX):].split("/", 1)[0]
            return await self.to_world(world_id, scope, body, send)
        if path == WORLDS and method == "GET":
            return await self.list_worlds(scope, send)
        if path == WORLDS and method == "POST":
            return await self.create(scope, body, send)
        if path == batch_split.PATH and method == "POST":
            return await batch_split.batch_step(self, scope, body, send)
        return await self.to_any(scope, body, send)  # scenes, the viewer, the schema, and every 404 or 405

    # ------------------------------------------------------------------ one shard

    async def to_world(self, world_id, scope, body, send):
        """A request for one world, to the shard serving it; if that shard is lost, once its worlds
        are elsewhere (a request not yet sent), or a 503 (one it may have acted on)."""
        handle = self.supervisor.shard_for(world_id)
        if handle is None:
            return await self.to_any(scope, body, send)  # no shard names such worlds: its 404 says so
        deadline = time.monotonic() + FAILOVER_WAIT_S
        while True:
            try:
                answer = await handle.connections.request(scope["method"], target_of(scope), scope["headers"], body)
                break
            except ShardUnreachable:
                self.supervisor.suspect(handle)
                moved = await self._moved(world_id, handle, deadline)
                if moved is None:
                    return await self._lost(send, "shard_unavailable", f"the shard serving world {world_id!r} "
                                            "cannot be reached and its worlds are not back elsewhere yet; try again "
                                            "shortly", world_id)
                handle = moved
            except ShardFailed:
                self.supervisor.suspect(handle)
                self.shard_failures += 1
                return await self._lost(send, "shard_failed", f"the shard serving world {world_id!r} stopped while it "
                                        "handled this request, which may or may not have been applied; the world "
                                        "comes back on another shard at its last kept state: GET it, or retry a step "
                                        "with `expected_step`", world_id)
        self.forwarded += 1
        if answer.status == 204 and scope["method"] == "DELETE":
            handle.changed(-1)
        await send_answer(send, answer.status, answer.headers, answer.body)

    async def _moved(self, world_id, lost, deadline):
        """The shard serving `world_id` once it is another than `lost` (None past the deadline)."""
        while time.monotonic() < deadline:
            handle = self.supervisor.shard_for(world_id)
            if handle is not None and handle is not lost:
                return handle
            await asyncio.sleep(0.05)
        return None

    async def _lost(self, send, code, detail, world_id=None):
        await send_json(send, 503, shard_lost(code, detail, world_id), [(b"retry-after", b"1")])

    async def to_any(self, scope, body, send, handle=None):
        """A request that names no world, to `handle` or any live shard (another if one cannot be
        reached: nothing was sent)."""
        tried = set()
        while True:
            if handle is None or handle.shard_id in tried:
                handle = next((h for h in self.supervisor.live() if h.shard_id not in tried), None)
            if handle is None:
                return await self._lost(send, "no_shard", "no shard is serving right now; try again shortly")
            try:
                answer = await handle.connections.request(scope["method"], target_of(scope), scope["headers"], body)
            except ShardUnreachable:
                self.supervisor.suspect(handle)
                tried.add(handle.shard_id)
                continue
            except ShardFailed:
                self.supervisor.suspect(handle)
                return await self._lost(send, "shard_failed", "the shard handling this request stopped; it may or "
                                        "may not have been applied")
            self.forwarded += 1
            return await send_answer(send, answer.status, answer.headers, answer.body)

    async def create(self, scope, body, send):
        """A new world (or `copies` of one) on the shard with the fewest worlds."""
        try:
            copies = parse_json_body(body).get("copies") if body else None
        except Exception:  # the shard's own parser names what is wrong with it
            copies = None
        count = copies if isinstance(copies, int) and not isinstance(copies, bool) and copies > 0 else 1
        await self.to_any(scope, body, send, handle=self.supervisor.least_loaded(count))

    # ------------------------------------------------------------------ every shard

    async def ask_all(self, method, path, headers, body=b""):
        """{shard handle: Answer or the ConnectionError} of one request to every live shard."""
        shards = self.supervisor.live()
        answers = await asyncio.gather(*(h.connections.request(method, path, headers, body) for h in shards),
                                       return_exceptions=True)
        out = {}
        for handle, answer in zip(shards, answers):
            if isinstance(answer, BaseException) and not isinstance(answer, ConnectionError):
                raise answer
            out[handle] = answer
        return out

    async def list_worlds(self, scope, send):
        answers = await self.ask_all("GET", target_of(scope), scope["headers"])
        worlds, capacity = [], 0
        for handle, answer in sorted(answers.items(), key=lambda item: int(item[0].shard_id[1:])):
            if isinstance(answer, ConnectionError) or answer.status != 200:
                continue  # a shard being replaced: its worlds show again once they are elsewhere
            listed = json.loads(answer.body)
            worlds += listed["worlds"]
            capacity += listed["max_worlds"]
        await send_json(send, 200, {"worlds": worlds, "max_worlds": capacity})
