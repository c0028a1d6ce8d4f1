"""The ingress's forwarding to a shard (service/shards/forward.py) against a real HTTP server on
loopback: answers come back whole on a kept connection, and an answer that arrives after the
shard was failed over is never passed on (another shard may have its worlds without it)."""
import asyncio

import pytest
import uvicorn
from fastapi import FastAPI

from service.shards.forward import ShardConnections, ShardFailed, ShardUnreachable

HEADERS = [(b"host", b"127.0.0.1"), (b"content-type", b"application/json")]


def slow_app(release):
    app = FastAPI()

    @app.post("/step")
    async def step(body: dict):
        await release.wait()
        return {"got": body}

    return app


async def serving(app):
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning"))
    task = asyncio.create_task(server.serve())
    while not server.started:
        await asyncio.sleep(0.01)
    return server, task, server.servers[0].sockets[0].getsockname()[1]


def test_answers_on_a_kept_connection_and_none_once_failed_over():
    async def scenario():
        release = asyncio.Event()
        server, task, port = await serving(slow_app(release))
        try:
            shard = ShardConnections("127.0.0.1", port)
            release.set()
            for i in range(3):
                answer = await shard.request("POST", b"/step", HEADERS, b'{"i": %d}' % i)
                assert answer.status == 200 and answer.body == b'{"got":{"i":%d}}' % i
            assert len(shard._idle) == 1  # one connection, reused
            release.clear()
            in_flight = asyncio.create_task(shard.request("POST", b"/step", HEADERS, b'{"i": 9}'))
            await asyncio.sleep(0.2)
            shard.close()  # the supervisor fails the shard over while it works on the request
            release.set()
            with pytest.raises(ShardFailed, match="failed over"):
                await in_flight
            with pytest.raises(ShardUnreachable):
                await shard.request("POST", b"/step", HEADERS, b"{}")
        finally:
            server.should_exit = True
            await task

    asyncio.run(scenario())
