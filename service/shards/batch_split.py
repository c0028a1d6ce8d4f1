"""POST /v1/batch/step at the ingress: a batch whose worlds live on one shard goes there whole; one
that spans shards is split into one batch per shard, sent at once, and the answers put back in
the request's order, each item's error naming its place in the request (`items[7].steps`), as
one process would. Each part is a batch of its own on its shard: it steps in lockstep there and
has that shard's `max_request_work`. A body the ingress cannot split (not JSON, not a batch,
over `max_batch_items`) goes whole to a shard, whose 4xx names the field.
"""
import asyncio
import json
import re

import msgpack
from pydantic_core import to_json

from service.errors import body_media_type, error_content, parse_json_body, parse_msgpack_body
from service.packing import MSGPACK
from service.shards.forward import ShardFailed, ShardUnreachable

PATH = "/v1/batch/step"
ITEM_INDEX = re.compile(r"items\[(\d+)\]")


def _media(scope):
    """The body's media type ("json", "msgpack" or None), as the shards' guard reads it."""
    content_type = dict(scope["headers"]).get(b"content-type", b"").decode("latin-1")
    return body_media_type(content_type)


def _parsed(body, media):
    """The body parsed as its media type says, or None where a shard would refuse it."""
    try:
        if body and media == "msgpack":
            return parse_msgpack_body(body)
        return parse_json_body(body) if body and media == "json" else None
    except Exception:
        return None


def plan(ingress, request):
    """[(shard handle, [request indexes])] for a batch (parsed) spanning shards, or None to send it whole."""
    if not isinstance(request, dict) or set(request) != {"items"} or not isinstance(request["items"], list):
        return None
    items = request["items"]
    if not items or len(items) > ingress.supervisor.settings.max_batch_items:
        return None
    parts = {}
    for i, item in enumerate(items):
        world_id = item.get("world_id") if isinstance(item, dict) else None
        handle = ingress.supervisor.shard_for(world_id) if isinstance(world_id, str) else None
        if handle is None:
            return None  # the whole batch to one shard: its 404 or 422 for this item, the others stepped
        parts.setdefault(handle, []).append(i)
    if len(parts) < 2:
        return None
    return [(handle, indexes) for handle, indexes in parts.items()], items


def _renumbered(value, indexes):
    """`value` with every `items[k]` (k an index within a part) written as the request's index."""
    if isinstance(value, str):
        return ITEM_INDEX.sub(lambda m: f"items[{indexes[int(m.group(1))]}]" if int(m.group(1)) < len(indexes)
                              else m.group(0), value)
    if isinstance(value, dict):
        return {k: _renumbered(v, indexes) if k in ("detail", "field", "message", "errors") else v
                for k, v in value.items()}
    if isinstance(value, list):
        return [_renumbered(v, indexes) for v in value]
    return value


def _failed_item(world_id, status, error):
    return {"world_id": world_id, "status": status, "result": None, "error": error}


async def batch_step(ingress, scope, body, send):
    media = _media(scope)
    request = _parsed(body, media)
    planned = plan(ingress, request)
    if planned is None:
        items = request.get("items") if isinstance(request, dict) else None
        first = items[0].get("world_id") if isinstance(items, list) and items and isinstance(items[0], dict) else None
        handle = ingress.supervisor.shard_for(first) if isinstance(first, str) else None
        return await ingress.to_any(scope, body, send, handle=handle)
    parts, items = planned
    target = scope.get("raw_path") or PATH.encode()

    async def send_part(handle, indexes):
        part = {"items": [items[i] for i in indexes]}
        payload = msgpack.packb(part, use_bin_type=True) if media == "msgpack" else json.dumps(part).encode()
        try:
            return await handle.connections.request("POST", target, scope["headers"], payload)
        except (ShardUnreachable, ShardFailed) as exc:
            ingress.supervisor.suspect(handle)
            return exc

    answers = await asyncio.gather(*(send_part(handle, indexes) for handle, indexes in parts))
    results = [None] * len(items)
    elapsed = work = 0
    packed = False  # as the shards answered: they read the Accept header as one process does
    for (handle, indexes), answer in zip(parts, answers):
        if isinstance(answer, ConnectionError) or answer.status != 200:
            status, error = _part_error(answer, handle)
            for i in indexes:
                results[i] = _failed_item(items[i]["world_id"], status, _renumbered(error, indexes))
            continue
        packed = dict(answer.headers).get(b"content-type", b"").startswith(MSGPACK.encode())
        stepped = msgpack.unpackb(answer.body, raw=False) if packed else json.loads(answer.body)
        for k, result in enumerate(stepped["results"]):
            if result.get("error") is not None:
                result["error"] = _renumbered(result["error"], indexes)
            results[indexes[k]] = result
        elapsed += stepped["elapsed_ms"]
        work += stepped["work"]
    merged = {"results": results, "elapsed_ms": elapsed, "work": work}
    if packed:
        data, media = msgpack.packb(merged, use_bin_type=True), MSGPACK.encode()
    else:
        data, media = to_json(merged, inf_nan_mode="null"), b"application/json"
    await send_answer_bytes(send, data, media)


def _part_error(answer, handle):
    """(status, error body) every item of a part gets when its shard did not answer the part."""
    if isinstance(answer, ShardUnreachable):
        return 503, error_content("shard_unavailable", f"shard {handle.shard_id} cannot be reached; its worlds come "
                                  "back on another shard: try again shortly")
    if isinstance(answer, ShardFailed):
        return 503, error_content("shard_failed", f"shard {handle.shard_id} stopped while it stepped this part of "
                                  "the batch, which may or may not have been applied: GET its worlds, or retry with "
                                  "`expected_step`")
    try:
        return answer.status, json.loads(answer.body)
    except ValueError:
        return answer.status, error_content("shard_error", f"shard {handle.shard_id} answered {answer.status}")


async def send_answer_bytes(send, data, media):
    await send({"type": "http.response.start", "status": 200,
                "headers": [(b"content-type", media), (b"content-length", b"%d" % len(data))]})
    await send({"type": "http.response.body", "body": data})
