"""Every error the API returns has one shape, names the offending field, and is never a 500.

    {"error": "validation_error", "detail": "steps: must be at most 10000", "field": "steps",
     "errors": [{"field": "steps", "message": "must be at most 10000", "type": "too_large"}]}

Request bodies are parsed strictly here rather than by FastAPI: Python's `json` module accepts
`NaN`, `Infinity` and turns `1e999` into infinity, and FastAPI's default 422 handler then fails
with a 500 trying to echo those values back. `StrictJSONRoute` refuses them up front, naming the
field, and the handlers below never echo input values at all. A msgpack body
(`Content-Type: application/msgpack`, as a binary snapshot comes back) is held to the same rules.
"""
import json
import logging
import math
import re

import msgpack

from fastapi import HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("hybrid_impulse.service")

# HTTP status -> default error code for errors raised without one.
STATUS_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
                405: "method_not_allowed", 409: "conflict", 413: "body_too_large", 415: "unsupported_media_type",
                422: "validation_error", 429: "too_many_worlds", 503: "unavailable"}

# Python floats end near 1.8e308: an integer literal beyond that cannot become a number here.
FLOAT_MAX_INT = 2 ** 1024
# A \uD800-\uDFFF escape: half of a UTF-16 pair; json decodes one alone to a string no UTF-8
# writer can encode (the response, the buffer's scene column).
SURROGATE_ESCAPE = re.compile(r"\\u[dD][89a-fA-F]")


class ApiError(Exception):
    """An error the client can act on: status, short code, message and the field it concerns."""

    def __init__(self, status, message, *, code=None, field=None, headers=None, extra=None):
        super().__init__(message)
        self.status = status
        self.code = code or STATUS_CODES.get(status, "error")
        self.message = message
        self.field = field
        self.headers = headers
        self.extra = extra  # more keys for the body (e.g. how far a world got), after the usual four


def error_content(code, detail, field=None, errors=None, extra=None):
    if errors is None:
        errors = [{"field": field, "message": detail, "type": code}] if field else []
    return {"error": code, "detail": detail, "field": field, "errors": list(errors), **(extra or {})}


def error_response(status, code, detail, field=None, errors=None, headers=None, extra=None):
    return JSONResponse(error_content(code, detail, field, errors, extra), status_code=status, headers=headers)


class BodyTooLarge(HTTPException):
    """Raised while the body streams in; an HTTPException so that FastAPI passes it through."""

    field = "body"

    def __init__(self, limit, close=False):
        super().__init__(413, f"the request body is over the limit of {limit} bytes",
                         headers={"connection": "close"} if close else None)


def field_path(loc):
    """('body', 'spec', 'bodies', 0, 'size') -> 'spec.bodies[0].size'; ('path', 'world_id') -> 'world_id'."""
    parts = list(loc)
    if parts and parts[0] in ("body", "path", "query", "header"):
        source = parts.pop(0)
        if not parts:
            return "body" if source == "body" else None
    out = ""
    for part in parts:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out or None


# ---------------------------------------------------------------- strict JSON bodies


def _out_of_range(value):
    if isinstance(value, float):
        return not math.isfinite(value)
    return isinstance(value, int) and not isinstance(value, bool) and abs(value) >= FLOAT_MAX_INT


def _lone_surrogate(value):
    """A string holding half a surrogate pair, or an object with such a key (named by the object's
    place: an error must not echo the key, which no UTF-8 writer can encode)."""
    texts = value if isinstance(value, dict) else [value] if isinstance(value, str) else ()
    return any("\ud800" <= c <= "\udfff" for text in texts for c in text)


def _first_where(data, test):
    """The location (tuple) of the first value, in document order, for which `test` holds, or None."""
    stack = [((), data)]
    while stack:
        where, value = stack.pop()
        if test(value):
            return where
        if isinstance(value, dict):
            stack.extend(((*where, k), v) for k, v in reversed(list(value.items())))
        elif isinstance(value, list):
            stack.extend(((*where, i), v) for i, v in reversed(list(enumerate(value))))
    return None


def parse_json_body(raw):
    """Parsed JSON, or RequestValidationError naming where it is malformed or non-finite."""
    refused = []

    def checked(convert):  # notes NaN, Infinity, 1e999 and 10**400: no float (every numeric field) holds them
        def parse(text):
            value = convert(text)
            if _out_of_range(value):
                refused.append(text)
            return value

        return parse

    def invalid(message, loc=("body",), kind="json_invalid"):
        return RequestValidationError([{"type": kind, "loc": loc, "msg": message}])

    repeated = {}  # id of an object -> (the object, kept alive so no id is reused; its first key given twice)

    def unique_keys(pairs):
        # json keeps the last of two equal keys; which one the client meant is anyone's guess
        # (and a refused NaN may sit in the one dropped), so a repeated key is refused.
        obj = dict(pairs)
        if len(obj) < len(pairs):
            seen = set()
            repeated[id(obj)] = obj, next(key for key, _ in pairs if key in seen or seen.add(key))
        return obj

    try:
        # Strict UTF-8 (RFC 8259): json.loads would take UTF-16 and encoded surrogates from bytes.
        text = raw.decode("utf-8-sig")
        data = json.loads(text, parse_constant=checked(float), parse_float=checked(float), parse_int=checked(int),
                          object_pairs_hook=unique_keys)
    except json.JSONDecodeError as exc:
        raise invalid(f"invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except UnicodeDecodeError:
        raise invalid("invalid JSON: the body is not UTF-8 text") from None
    except ValueError as exc:  # e.g. an integer literal longer than Python's 4300-digit limit
        raise invalid(f"invalid JSON: {exc}") from None
    except RecursionError:
        raise invalid("invalid JSON: nested too deeply") from None
    if SURROGATE_ESCAPE.search(text):  # a pair decodes to one character; only a lone half is refused
        where = _first_where(data, _lone_surrogate)
        if where is not None:
            raise invalid("must be Unicode text: a \\uD800-\\uDFFF escape outside a surrogate pair is not a "
                          "character", ("body", *where), "string_unicode")
    if repeated:
        where = _first_where(data, lambda value: isinstance(value, dict) and id(value) in repeated)
        obj = data
        for part in where:
            obj = obj[part]
        raise invalid("appears twice in its object; give each key once", ("body", *where, repeated[id(obj)][1]),
                      "duplicate_key")
    if refused:
        where = _first_where(data, _out_of_range)
        raise invalid("must be a finite number within the float range (NaN, Infinity and out-of-range "
                      "literals such as 1e999 or a 400-digit integer are refused)", ("body", *where),
                      "finite_number")
    return data


MSGPACK_BODY_TYPES = ("application/msgpack", "application/x-msgpack")
# Values a msgpack body may hold: what JSON can say, and bytes (a binary snapshot's arrays).
PLAIN_TYPES = (dict, list, str, bytes, int, float, bool, type(None))


def _not_plain(value):
    """A value a JSON body could not hold either (a map with a non-text key, an extension type)
    or a number out of range."""
    if isinstance(value, dict):
        return not all(isinstance(key, str) for key in value)
    return not isinstance(value, PLAIN_TYPES) or _out_of_range(value)


def parse_msgpack_body(raw):
    """A parsed msgpack body, held to parse_json_body's rules (text keys, each once, finite
    numbers; binary values stay bytes), or RequestValidationError naming where it breaks one."""
    repeated = {}

    def unique_keys(pairs):
        obj = dict(pairs)
        if len(obj) < len(pairs):
            repeated[id(obj)] = obj
        return obj

    def invalid(message, loc=("body",), kind="msgpack_invalid"):
        return RequestValidationError([{"type": kind, "loc": loc, "msg": message}])

    try:
        data = msgpack.unpackb(raw, raw=False, strict_map_key=False, object_pairs_hook=unique_keys)
    except (ValueError, TypeError, msgpack.UnpackException) as exc:  # cut short, extra bytes, bad UTF-8
        raise invalid(f"invalid msgpack: {type(exc).__name__}") from None
    if repeated:
        where = _first_where(data, lambda value: isinstance(value, dict) and id(value) in repeated)
        raise invalid("repeats a key in this map; give each key once", ("body", *where), "duplicate_key")
    where = _first_where(data, _not_plain)
    if where is not None:
        raise invalid("must be a map with text keys, a list, text, bytes, or a finite number within the float "
                      "range", ("body", *where), "plain_value")
    return data


def body_media_type(content_type):
    """"json", "msgpack", or None for a body this service does not read."""
    if not content_type:
        return None
    media = content_type.split(";", 1)[0].strip().lower()
    if media == "application/json" or (media.startswith("application/") and media.endswith("+json")):
        return "json"
    return "msgpack" if media in MSGPACK_BODY_TYPES else None


def _as_json_request(request, raw, data):
    """The request as FastAPI reads a parsed JSON body: its content type said as JSON, the body
    and its parse cached (Starlette keeps them in `_body` and `_json`)."""
    scope = dict(request.scope)
    scope["headers"] = [(k, v) for k, v in scope["headers"] if k != b"content-type"]
    scope["headers"].append((b"content-type", b"application/json"))
    out = Request(scope, request.receive)
    out._body, out._json = raw, data
    return out


class StrictJSONRoute(APIRoute):
    """An APIRoute whose body, JSON or msgpack, is parsed by `parse_json_body` or
    `parse_msgpack_body` before FastAPI sees it."""

    def get_route_handler(self):
        handler = super().get_route_handler()

        async def strict_handler(request: Request):
            media = body_media_type(request.headers.get("content-type"))
            if media is not None:
                raw = await request.body()
                if raw and media == "json":
                    # Starlette caches the parsed body here; FastAPI then reads it without reparsing.
                    request._json = parse_json_body(raw)
                elif raw:
                    request = _as_json_request(request, raw, parse_msgpack_body(raw))
            return await handler(request)

        return strict_handler


# ---------------------------------------------------------------- handlers


async def _api_error(request, exc: ApiError):
    return error_response(exc.status, exc.code, f"{exc.field}: {exc.message}" if exc.field else exc.message,
                          exc.field, [{"field": exc.field, "message": exc.message, "type": exc.code}], exc.headers,
                          exc.extra)


async def _validation_error(request, exc: RequestValidationError):
    errors = []
    for err in exc.errors():
        message = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        errors.append({"field": field_path(err.get("loc", ())), "message": message, "type": err.get("type")})
    first = errors[0] if errors else {"field": None, "message": "invalid request"}
    detail = f"{first['field']}: {first['message']}" if first["field"] else first["message"]
    return error_response(422, "validation_error", detail, first["field"], errors)


async def _http_error(request, exc: HTTPException):
    code = STATUS_CODES.get(exc.status_code, "error")
    detail = exc.detail if isinstance(exc.detail, str) else code.replace("_", " ")
    return error_response(exc.status_code, code, detail, getattr(exc, "field", None),
                          headers=getattr(exc, "headers", None))


async def _unexpected(request, exc: Exception):
    # A bug, not bad input; logged with its traceback, answered without internals.
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return error_response(500, "internal_error", "internal error (logged on the server)")


# The app's exception handlers (FastAPI(exception_handlers=...)).
HANDLERS = {ApiError: _api_error, RequestValidationError: _validation_error, StarletteHTTPException: _http_error,
            Exception: _unexpected}
