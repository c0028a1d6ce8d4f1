"""Answers in JSON (the default) or msgpack (`Accept: application/msgpack`), by the client's choice.

msgpack answers hold the same keys as JSON ones, with each state a packed float64 block, (bodies,
6): x, y, angle, vx, vy, angular velocity (service.world_store.packed_bodies), and snapshots'
arrays as raw bytes. It is a maintained format (msgpack, with a C extension) that any language
reads; a state block costs one copy of the numbers, where JSON writes every number as text.
Errors stay JSON.
"""
import msgpack
from fastapi import Request, Response
from pydantic_core import to_json

MSGPACK = "application/msgpack"
MSGPACK_TYPES = (MSGPACK, "application/x-msgpack")
JSON_TYPES = ("application/json", "*/*", "application/*")
# For the OpenAPI schema: a route that can answer msgpack says so beside its JSON model.
MSGPACK_CONTENT = {MSGPACK: {"schema": {"type": "string", "format": "binary"}}}


def wants_msgpack(request: Request):
    """Whether the Accept header prefers msgpack to JSON (a q of 0 refuses a type)."""
    accept = request.headers.get("accept")
    if not accept or "msgpack" not in accept:
        return False
    best_msgpack = best_json = 0.0
    for part in accept.split(","):
        media, *params = [piece.strip() for piece in part.split(";")]
        quality = 1.0
        for param in params:
            name, _, value = param.partition("=")
            if name.strip().lower() == "q":
                try:
                    quality = float(value)
                except ValueError:
                    quality = 0.0
        media = media.lower()
        if media in MSGPACK_TYPES:
            best_msgpack = max(best_msgpack, quality)
        elif media in JSON_TYPES:
            best_json = max(best_json, quality)
    return best_msgpack > 0.0 and best_msgpack >= best_json


def answer(body, packed, status_code=200, headers=None):
    """`body` as msgpack (`packed`) or as JSON, serialised once (non-finite numbers as null in JSON)."""
    if packed:
        return Response(msgpack.packb(body, use_bin_type=True), status_code=status_code, media_type=MSGPACK,
                        headers=headers)
    return Response(to_json(body, inf_nan_mode="null"), status_code=status_code, media_type="application/json",
                    headers=headers)
