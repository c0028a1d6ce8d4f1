"""JSON responses serialised straight to bytes, for hot routes whose shape the code guarantees.

With a response model, FastAPI validates the returned dict against it and then serialises the
result: a second pass over every number of the state. The step route builds its body from
`WorldEntry.detail()` and `step_world`, whose shapes tests hold to the schema, so it serialises
once, with the same Rust serialiser FastAPI would use (non-finite numbers as null, as JSON has
none). The route keeps `response_model` for its OpenAPI schema.
"""
from fastapi import Response
from pydantic_core import to_json


def json_bytes_response(content, status_code=200, headers=None):
    return Response(to_json(content, inf_nan_mode="null"), status_code=status_code, headers=headers,
                    media_type="application/json")
