"""Three ASGI middlewares: per-route request metrics, the request body limit (413), and the guard
against other sites and rebound DNS names (trusted Host, same-origin, JSON-only mutations).

Plain ASGI rather than Starlette's BaseHTTPMiddleware: they sit on every request, and this
costs a function call instead of an extra task and queue per request.
"""
import json
import time
from urllib.parse import urlsplit

from service.errors import BodyTooLarge, body_media_type, error_content

# Any other method a client invents is counted as "other": labels stay a bounded set.
METHODS = {"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"}
MUTATING = {"POST", "PUT", "PATCH", "DELETE"}
WITH_BODY = {"POST", "PUT", "PATCH"}
# Sec-Fetch-Site values of requests a page of this server (or no page at all) makes.
OWN_FETCH_SITES = {"same-origin", "none"}


def header(scope, name):
    """The last value of a request header (bytes name, lowercase) as text, or None."""
    found = None
    for key, value in scope["headers"]:
        if key == name:
            found = value
    return found.decode("latin-1") if found is not None else None


async def send_error(send, status, code, detail, field, close=False):
    body = json.dumps(error_content(code, detail, field)).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if close:
        headers.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


async def drain(receive, limit):
    """Read and drop the rest of a request body, at most `limit` bytes; True if it all arrived."""
    seen = 0
    while True:
        message = await receive()
        if message["type"] != "http.request":
            return False  # the client went away
        seen += len(message.get("body", b""))
        if not message.get("more_body", False):
            return True
        if seen > limit:
            return False


class BodyLimitMiddleware:
    """Refuse request bodies over `max_bytes` with 413, by Content-Length or while streaming.

    The body is read and dropped (up to `drain_bytes`) before the 413 goes out: a server that
    closes with unread data makes the kernel reset the connection, and clients that send the
    whole body before reading (urllib, requests) then never see the answer. A client that asked
    `Expect: 100-continue` has sent nothing yet, so it gets the 413 at once.
    """

    def __init__(self, app, max_bytes, drain_bytes):
        self.app = app
        self.max_bytes = max_bytes
        self.drain_bytes = drain_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        raw = header(scope, b"content-length")
        declared = None if raw is None else (int(raw) if raw.strip().isdigit() else -1)
        if declared is not None and declared < 0:
            return await send_error(send, 400, "bad_request", "malformed Content-Length header", "content-length",
                                    close=True)
        waits_for_continue = (header(scope, b"expect") or "").lower() == "100-continue"
        if declared is not None and declared > self.max_bytes:
            drained = (not waits_for_continue and declared <= self.drain_bytes
                       and await drain(receive, self.drain_bytes))
            return await send_error(send, 413, "body_too_large", f"the request body of {declared} bytes is over "
                                    f"the limit of {self.max_bytes} bytes", "body",
                                    close=not drained or waits_for_continue)

        received = 0

        async def limited_receive():
            # A chunked body has no Content-Length: count it as it arrives. FastAPI passes
            # an HTTPException raised while it reads the body on to the error handlers.
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    complete = not message.get("more_body", False) or await drain(receive, self.drain_bytes)
                    raise BodyTooLarge(self.max_bytes, close=not complete)
            return message

        return await self.app(scope, limited_receive, send)


def host_name(value):
    """'Example.org:8000' -> 'example.org'; '[::1]:80' -> '::1'; None for a missing or odd value."""
    if not value:
        return None
    value = value.strip().lower()
    if value.startswith("["):
        end = value.find("]")
        return value[1:end] if end > 0 else None
    name, _, port = value.rpartition(":") if value.count(":") == 1 else (value, "", "")
    if port and not port.isdigit():
        return None
    return name or None


class RequestGuardMiddleware:
    """What keeps other web pages out, though the server listens on loopback only:

    - the Host must be one of `allowed_hosts` (a DNS-rebinding page sends its own name), 400;
    - a mutating request (POST, PUT, PATCH, DELETE) carrying an `Origin` must come from this
      server's own origin, and one with `Sec-Fetch-Site` from the same origin, 403;
    - a POST, PUT or PATCH must say `Content-Type: application/json` (or msgpack) even with an
      empty body, 415: a page can send text/plain or form posts to another site without asking
      first, never JSON or msgpack.
    """

    def __init__(self, app, allowed_hosts):
        self.app = app
        self.any_host = "*" in allowed_hosts
        self.allowed = frozenset(allowed_hosts)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        host = header(scope, b"host")
        if not self.any_host and host_name(host) not in self.allowed:
            return await send_error(send, 400, "untrusted_host", f"this server does not answer to the host {host!r} "
                                    f"(allowed: {', '.join(sorted(self.allowed))}; set HYBRID_IMPULSE_ALLOWED_HOSTS)",
                                    "host")
        method = scope.get("method", "")
        if method in MUTATING:
            refusal = self._cross_site(scope, host)
            if refusal is not None:
                return await send_error(send, 403, "foreign_origin", refusal, "origin")
            if method in WITH_BODY and body_media_type(header(scope, b"content-type")) is None:
                return await send_error(send, 415, "unsupported_media_type", "this route takes `Content-Type: "
                                        "application/json` or `application/msgpack` (also with an empty body)",
                                        "content-type")
        return await self.app(scope, receive, send)

    def _cross_site(self, scope, host):
        origin = header(scope, b"origin")
        if origin is not None:
            parts = urlsplit(origin.strip().lower())
            if origin.strip().lower() == "null" or parts.scheme not in ("http", "https") or \
                    parts.netloc != (host or "").strip().lower():
                return f"a request from the origin {origin!r} may not change this server's state"
        site = header(scope, b"sec-fetch-site")
        if site is not None and site.strip().lower() not in OWN_FETCH_SITES:
            return f"a {site!r} request may not change this server's state"
        return None


class RequestMetricsMiddleware:
    """Count requests and time them by route template (`/v1/worlds/{world_id}`), never by raw path."""

    def __init__(self, app, metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status = 500

        async def send_and_note(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_note)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            method = scope.get("method") if scope.get("method") in METHODS else "other"
            self.metrics.observe_request(method, template, status, time.perf_counter() - start)
