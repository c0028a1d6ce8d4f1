"""Request and response bodies of the HTTP API (they are also its OpenAPI schema).

Requests are strict: unknown keys, keys given twice, booleans for numbers and strings for numbers
are refused, so a typo gets a 422 naming the field rather than a silently ignored option. Scene specifications
are passed through as mappings and validated by the engine, which names the field itself.
"""
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

SolverKind = Literal["analytic", "learned", "hybrid"]
JobState = Literal["queued", "running", "succeeded", "rejected", "superseded", "failed"]

FiniteNumber = Annotated[float, Field(strict=True, allow_inf_nan=False)]
# Catalog names are lowercase words with an optional numeric suffix (`pyramid_20`, `bomb_box_-25`):
# nothing that could spell a path.
SCENE_NAME = r"^[a-z][a-z_]*(_-?[0-9]+)?$"
SceneName = Annotated[str, Field(min_length=1, max_length=64, pattern=SCENE_NAME, examples=["bomb_stack"])]
# Response numbers: a world whose state blew up reports its non-finite values as null.
Number = float | None


class Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ------------------------------------------------------------------ errors


class ErrorItem(BaseModel):
    field: str | None = Field(description="where: `steps`, `spec.bodies[2].size`, `world_id`, or null")
    message: str
    type: str | None = None


class ErrorResponse(BaseModel):
    error: str = Field(description="a short machine-readable code, e.g. `validation_error`, `not_found`")
    detail: str = Field(description="what went wrong, for a person")
    field: str | None = Field(None, description="the first offending field, if any")
    errors: list[ErrorItem] = Field(default_factory=list)
    # buffer_unavailable only: how far the world got before its cases could not be stored.
    world_id: str | None = Field(None, description="buffer_unavailable: the world stepped")
    step: int | None = Field(None, description="buffer_unavailable: the world's step count now")
    steps_done: int | None = Field(None, description="buffer_unavailable: steps this request advanced")


# Every router documents these in place of FastAPI's default 422 shape, which this API does not use.
ERROR_RESPONSES = {
    413: {"model": ErrorResponse, "description": "the request body is over the server's limit"},
    422: {"model": ErrorResponse, "description": "invalid request; `field` names what to fix"},
}


# ------------------------------------------------------------------ scenes


class SceneInfo(BaseModel):
    name: str
    description: str


class SceneList(BaseModel):
    scenes: list[SceneInfo]


# ------------------------------------------------------------------ worlds


class CreateWorld(Request):
    scene: SceneName | None = Field(None, description="a built-in scene (GET /v1/scenes); or give `spec`")
    params: dict[str, FiniteNumber] | None = Field(
        None, max_length=16, description="parameters of the built-in scene, e.g. {\"x\": -2.5}")
    spec: dict[str, Any] | None = Field(None, description="an inline impulse-scene/1 scene; or give `scene`")
    solver: SolverKind = "hybrid"
    model_k: Annotated[int, Field(strict=True, ge=0, le=10, description=(
        "learned and hybrid: use the registered model of the scene's method with this many analytic "
        "passes before the network (GET /v1/learner/models shows each model's k_iterations); "
        "default: the active model"))] | None = None

    @model_validator(mode="after")
    def _one_source(self):
        if (self.scene is None) == (self.spec is None):
            raise ValueError("give exactly one of `scene` (a built-in name) or `spec` (an impulse-scene/1 scene)")
        if self.params is not None and self.scene is None:
            raise ValueError("`params` apply to a built-in `scene` only")
        return self


class StepRequest(Request):
    steps: Annotated[int, Field(strict=True, ge=1, description="steps to advance (at most the server's max_steps)")] = 1
    include_contacts: Annotated[bool, Field(strict=True, description=(
        "also return the last step's contact points and who solved each (the viewer draws them)"))] = False


class WorldState(BaseModel):
    position: list[list[Number]]
    rotation: list[Number]
    velocity: list[list[Number]]
    angular_velocity: list[Number]


class WorldSummary(BaseModel):
    world_id: str
    scene: str
    solver: SolverKind
    model_version: str | None
    step: int
    time: float
    bodies: int
    contacts: int = Field(description="contact points in the last step")
    finite: bool = Field(description="false once any position, angle or velocity is NaN or infinite")


class WorldDetail(WorldSummary):
    state: WorldState


class StepStats(BaseModel):
    """Totals over the steps of one request."""

    steps: int
    arbiters: int = Field(description="arbiter solves: touching body pairs, summed over the steps")
    contacts: int = Field(description="contact points solved, summed over the steps")
    learned: int = Field(description="arbiter solves the model answered, with a certificate")
    converged: int = Field(0, description="arbiter solves the cheap passes had already converged, with a "
                                          "certificate and no network call")
    deferred: int = Field(description="arbiter solves deferred to the analytic solver")
    deferral_reasons: dict[str, int]
    elapsed_ms: float = Field(description="time spent stepping, excluding HTTP")
    work: int = Field(0, description="work spent: bodies plus arbiters x solver passes, summed over the steps")


class ContactPoint(BaseModel):
    position: list[Number]
    kind: Literal["analytic", "learned", "converged", "deferred", "asleep"]


class WorldStepped(WorldDetail):
    stats: StepStats
    contact_points: list[ContactPoint] | None = Field(
        None, description="with include_contacts: the last step's contact points")
    truncated: bool = Field(False, description="true when the request stopped before all its steps: "
                                               "`stats.steps` were made, and the state is where they led")
    truncated_reason: Literal["request_work", "world_budget", "client_gone"] | None = Field(
        None, description="request_work: the per-request work budget (max_request_work) ran out; "
                          "world_budget: a step left the world over max_pairs or max_step_work")


class WorldList(BaseModel):
    worlds: list[WorldSummary]
    max_worlds: int


# ------------------------------------------------------------------ learner


class TrainRequest(Request):
    seed: Annotated[int, Field(strict=True, ge=0, le=2**31 - 1)] = 0


class TrainAccepted(BaseModel):
    job_id: str
    status_url: str


class Job(BaseModel):
    job_id: str
    state: JobState
    seed: int
    progress: float | None = Field(None, description="0 to 1, as the retraining reports it")
    stage: str | None = Field(None, description="what the retraining is doing now")
    metrics: dict[str, Any] | None = None
    model_version: str | None = None
    error: str | None = None
    created: float
    started: float | None = None
    finished: float | None = None


class JobList(BaseModel):
    jobs: list[Job]


class ModelList(BaseModel):
    active: str | None
    versions: list[dict[str, Any]]


class Activated(BaseModel):
    active: str


class BufferSummary(BaseModel):
    size: int
    by_reason: dict[str, int]
    by_scene: dict[str, int]
    cases_per_second: int = Field(description="each hybrid world's budget of cases per simulated second "
                                              "(buffer_cases_per_second)")
    policy: str = Field(description="how a world spends its budget")


# ------------------------------------------------------------------ health


class Health(BaseModel):
    status: Literal["ok"]


class Readiness(BaseModel):
    ready: bool
    model_version: str | None
    worlds: int
    max_worlds: int
    reasons: list[str] = Field(description="why not ready; empty when ready")
