"""The floor `bench service` measures the service against: FastAPI's own sync POST handler with a
pydantic body, answering a small JSON object, under the same uvicorn (httptools) as `serve`.

    python -m uvicorn bench.trivial_service:app --port 0 --http httptools --no-access-log
"""
from fastapi import FastAPI
from pydantic import BaseModel

app = FastAPI()


class Step(BaseModel):
    steps: int = 1


@app.post("/v1/worlds/{world_id}/step")
def step(world_id: str, request: Step):
    # A sync handler, as FastAPI runs one: on its thread pool, off the event loop.
    return {"world_id": world_id, "step": request.steps}
