"""HTTP/1.1 to one shard on keep-alive connections, reused request after request: the ingress's
whole cost of forwarding is writing the request and reading the answer, with no HTTP library in
between (docs/notes/2026-12-25-past-one-process.md measured the designs).

A request either never reached the shard (`ShardUnreachable`: it may be sent again once the
world's shard is known) or it did and no whole answer came back (`ShardFailed`: it may have been
acted on, so it is never sent again; the client's `expected_step` makes its own retry safe).
"""
import asyncio
import time

# Request headers a proxy does not pass on (hop by hop, or recomputed here). `expect`: the body
# is sent whole with the head, so the shard must not answer 100 Continue first.
HOP_HEADERS = frozenset({b"connection", b"keep-alive", b"proxy-connection", b"transfer-encoding", b"te", b"trailer",
                         b"upgrade", b"content-length", b"expect"})
# Answer headers not passed back: the ingress's own server frames the answer again, with its own
# `date` and `server` (passed on, the client would get each twice).
ANSWER_HOP_HEADERS = frozenset({b"connection", b"keep-alive", b"transfer-encoding", b"date", b"server"})
# A connection idle longer than this is closed rather than reused (the shards keep theirs far
# longer), so a request never meets a connection the shard is just closing.
IDLE_S = 120.0
MAX_IDLE = 64
HEAD_LIMIT = 64 * 1024


class ShardUnreachable(ConnectionError):
    """No connection to the shard: the request was not sent."""


class ShardFailed(ConnectionError):
    """The request went out and no whole answer came back: the shard may have acted on it."""


class Answer:
    __slots__ = ("status", "headers", "body")

    def __init__(self, status, headers, body):
        self.status, self.headers, self.body = status, headers, body


class ShardConnections:
    """Keep-alive connections to one shard's HTTP server."""

    def __init__(self, host, port):
        self.host, self.port = host, port
        self._idle = []  # (reader, writer, when it went idle)
        self.closed = False  # set from any thread (the shard is gone); the loop drops its connections

    async def _connection(self):
        if self.closed:
            self._drop_idle()
            raise ShardUnreachable(f"{self.host}:{self.port}: the shard is gone")
        while self._idle:
            reader, writer, since = self._idle.pop()
            if time.monotonic() - since < IDLE_S and not reader.at_eof() and not writer.is_closing():
                return reader, writer, True
            writer.close()
        try:
            reader, writer = await asyncio.open_connection(self.host, self.port, limit=HEAD_LIMIT)
        except OSError as exc:
            raise ShardUnreachable(f"{self.host}:{self.port}: {exc}") from None
        return reader, writer, False

    async def request(self, method, target, headers, body=b""):
        """The shard's Answer to one request (headers: ASGI-style (name, value) byte pairs)."""
        reader, writer, reused = await self._connection()
        head = [f"{method} ".encode(), target, b" HTTP/1.1\r\n"]
        for name, value in headers:
            if name not in HOP_HEADERS:
                head += [name, b": ", value, b"\r\n"]
        head.append(b"content-length: %d\r\n\r\n" % len(body))
        try:
            writer.write(b"".join(head) + body)
            answer, keep = await _read_answer(reader, method)
        except (OSError, asyncio.IncompleteReadError, ValueError, asyncio.LimitOverrunError) as exc:
            writer.close()
            if reused and isinstance(exc, asyncio.IncompleteReadError) and not exc.partial:
                # A kept connection closed under us before any byte came back: the shard closed it
                # idle, never reading this request. Once more on a new one.
                return await self.request(method, target, headers, body)
            raise ShardFailed(f"{self.host}:{self.port}: {type(exc).__name__}: {exc}") from None
        except BaseException:
            writer.close()  # cancelled mid-answer: the connection's state is unknown
            raise
        if self.closed:
            # Failed over while it answered: another shard may already have taken in its worlds
            # without what this answer acknowledges, so the answer must not reach the client.
            writer.close()
            raise ShardFailed(f"{self.host}:{self.port}: the shard was failed over while it answered")
        if keep and len(self._idle) < MAX_IDLE:
            self._idle.append((reader, writer, time.monotonic()))
        else:
            writer.close()
        return answer

    def close(self):
        """No more requests to this shard (any thread), and no answer from it passed on after this
        (the supervisor calls it before another shard takes in its worlds): its kept connections
        go at the next request."""
        self.closed = True

    def _drop_idle(self):
        while self._idle:
            self._idle.pop()[1].close()


async def _read_answer(reader, method):
    """(Answer, whether the connection can be used again)."""
    status_line = await reader.readuntil(b"\r\n")
    parts = status_line.split(None, 2)
    if len(parts) < 2 or not parts[0].startswith(b"HTTP/1."):
        raise ValueError(f"not an HTTP answer: {status_line[:80]!r}")
    status = int(parts[1])
    headers, length, chunked, keep = [], None, False, parts[0] == b"HTTP/1.1"
    while (line := await reader.readuntil(b"\r\n")) != b"\r\n":
        name, _, value = line.partition(b":")
        name, value = name.strip().lower(), value.strip()
        if name == b"content-length":
            length = int(value)
        elif name == b"transfer-encoding":
            chunked = b"chunked" in value.lower()
        elif name == b"connection":
            keep = value.lower() != b"close"
        if name not in ANSWER_HOP_HEADERS:
            headers.append((name, value))
    if method == "HEAD" or status in (204, 304) or 100 <= status < 200:
        return Answer(status, headers, b""), keep
    if chunked:
        body = bytearray()
        while (size := int((await reader.readuntil(b"\r\n")).split(b";")[0], 16)) > 0:
            body += await reader.readexactly(size)
            await reader.readexactly(2)
        while await reader.readuntil(b"\r\n") != b"\r\n":
            pass  # trailers
        body = bytes(body)
        headers = [(n, v) for n, v in headers if n != b"content-length"] + [(b"content-length", b"%d" % len(body))]
        return Answer(status, headers, body), keep
    if length is not None:
        return Answer(status, headers, await reader.readexactly(length)), keep
    return Answer(status, headers, await reader.read()), False
