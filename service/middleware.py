"""Two ASGI middlewares: the request body limit (413) and per-route request metrics.

Plain ASGI rather than Starlette's BaseHTTPMiddleware: they sit on every request, and this
costs a function call instead of an extra task and queue per request.
"""
import json
import time

# Any other method a client invents is counted as "other": labels stay a bounded set.
METHODS = {"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"}

from service.errors import BodyTooLarge, error_content


class BodyLimitMiddleware:
    """Refuse request bodies over `max_bytes` with 413, by Content-Length or while streaming."""

    def __init__(self, app, max_bytes):
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = None
        for name, value in scope["headers"]:
            if name == b"content-length":
                declared = int(value) if value.isdigit() else -1
        if declared is not None and (declared > self.max_bytes or declared < 0):
            if declared >= 0:
                status, content = 413, error_content(
                    "body_too_large", f"the request body of {declared} bytes is over the limit of "
                                      f"{self.max_bytes} bytes", "body")
            else:
                status, content = 400, error_content("bad_request", "malformed Content-Length header",
                                                     "content-length")
            body = json.dumps(content).encode()
            await send({"type": "http.response.start", "status": status,
                        "headers": [(b"content-type", b"application/json"),
                                    (b"content-length", str(len(body)).encode()), (b"connection", b"close")]})
            await send({"type": "http.response.body", "body": body})
            return None

        received = 0

        async def limited_receive():
            # A chunked body has no Content-Length: count it as it arrives. FastAPI passes
            # an HTTPException raised while it reads the body on to the error handlers.
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise BodyTooLarge(self.max_bytes)
            return message

        return await self.app(scope, limited_receive, send)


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
            self.metrics.latency.observe(time.perf_counter() - start, method=method, route=template)
            self.metrics.requests.inc(method=method, route=template, status=status)
