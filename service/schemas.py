"""Request and response bodies of the HTTP API (they are also its OpenAPI schema).

Requests are strict: unknown keys, keys given twice, booleans for numbers and strings for numbers
are refused, so a typo gets a 422 naming the field rather than a silently ignored option. Scene specifications
are passed through as mappings and validated by the engine, which names the field itself.
"""
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, WrapValidator, model_validator

SolverKind = Literal["analytic", "learned", "hybrid"]
JobState = Literal["queued", "running", "succeeded", "rejected", "superseded", "failed"]

FiniteNumber = Annotated[float, Field(strict=True, allow_inf_nan=False)]
# Catalog names are lowercase words with an optional numeric suffix (`pyramid_20`, `bomb_box_-25`):
# nothing that could spell a path.
SCENE_NAME = r"^[a-z][a-z_]*(_-?[0-9]+)?$"
SceneName = Annotated[str, Field(min_length=1, max_length=64, pattern=SCENE_NAME, examples=["bomb_stack"])]
# Response numbers: a world whose state blew up reports its non-finite values as null.
Number = float | None
Vector = Annotated[list[FiniteNumber], Field(min_length=2, max_length=2)]
# Actions per step request or batch item, and items per batch, at most (the body limit bounds
# them too; the server's max_batch_items may be lower).
MAX_ACTIONS = 4096
MAX_BATCH_ITEMS = 4096
MAX_COPIES = 1024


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
    # buffer_unavailable: how far the world got before its cases could not be stored;
    # step_mismatch: where the world is.
    world_id: str | None = Field(None, description="buffer_unavailable, step_mismatch: the world")
    step: int | None = Field(None, description="buffer_unavailable, step_mismatch: the world's step count now")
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
    scene: SceneName | None = Field(None, description="a built-in scene (GET /v1/scenes); or give `spec` or `snapshot`")
    params: dict[str, FiniteNumber] | None = Field(
        None, max_length=16, description="parameters of the built-in scene, e.g. {\"x\": -2.5}")
    spec: dict[str, Any] | None = Field(None, description="an inline impulse-scene/1 scene; or give `scene`")
    snapshot: dict[str, Any] | None = Field(None, description=(
        "a snapshot document (GET /v1/worlds/{id}/snapshot, JSON form): a world that continues exactly as "
        "the original would have, with the original's solver and model version"))
    solver: SolverKind | None = Field(None, description="analytic, learned or hybrid (default hybrid; a snapshot "
                                                        "carries its own)")
    model_k: Annotated[int, Field(strict=True, ge=0, le=10, description=(
        "learned and hybrid: use the registered model of the scene's method with this many analytic "
        "passes before the network (GET /v1/learner/models shows each model's k_iterations); "
        "default: the active model"))] | None = None
    copies: Annotated[int, Field(strict=True, ge=1, le=MAX_COPIES, description=(
        "create this many identical worlds at once (branching a snapshot, or a batch of one scene); "
        "the answer is then `world_ids`"))] | None = None

    @model_validator(mode="after")
    def _one_source(self):
        if sum(source is not None for source in (self.scene, self.spec, self.snapshot)) != 1:
            raise ValueError("give exactly one of `scene` (a built-in name), `spec` (an impulse-scene/1 scene) "
                             "or `snapshot` (a snapshot document)")
        if self.params is not None and self.scene is None:
            raise ValueError("`params` apply to a built-in `scene` only")
        return self


class WorldsCreated(BaseModel):
    world_ids: list[str] = Field(description="the new worlds, all in the same state")
    world: "WorldDetail" = Field(description="the first of them (every copy is the same)")


def _body_ref(value, _handler):
    """A body's index (a whole number, not a boolean) or name: one error naming the field, not one per alternative."""
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise ValueError("must be a body index (an integer) or a body name")
    if isinstance(value, int) and value < 0:
        raise ValueError("must be a body index, 0 or more")
    if isinstance(value, str) and not 1 <= len(value) <= 64:
        raise ValueError("must be a body name of 1 to 64 characters")
    return value


BodyRef = Annotated[int | str, WrapValidator(_body_ref)]


class Action(Request):
    """What to do to one body: a force and torque held for the request's steps, an impulse at a
    point applied once before the first step, a velocity set before the first step."""

    body: BodyRef = Field(description="the body's index, or its name in the scene")
    force: Vector | None = Field(None, description="N, world frame, held: v += dt F / m before every step")
    torque: FiniteNumber | None = Field(None, description="N m, held: w += dt T / I before every step")
    impulse: Vector | None = Field(None, description="N s, world frame, once before the first step")
    point: Vector | None = Field(None, description="where the impulse acts, world frame (default: the centre)")
    velocity: Vector | None = Field(None, description="m/s, set before the first step")
    angular_velocity: FiniteNumber | None = Field(None, description="rad/s, set before the first step")


Steps = Annotated[int, Field(strict=True, ge=1, description="steps to advance (at most the server's max_steps)")]
Actions = Annotated[list[Action], Field(max_length=MAX_ACTIONS, description=(
    "per body: `force`/`torque` held for every step of the request, `impulse` (at `point`) and "
    "`velocity`/`angular_velocity` applied once before the first; a bad one changes nothing"))]


# What a retried step request carries so it is never stepped twice.
ExpectedStep = Annotated[int, Field(strict=True, ge=0, description=(
    "the world's step count this request expects to start from (the `step` of its last answer): a world "
    "elsewhere, say because the request was made before and this is its retry, is not stepped (409 "
    "`step_mismatch`, with the world's `step`)"))]


class StepRequest(Request):
    steps: Steps = 1
    expected_step: ExpectedStep | None = None
    include_contacts: Annotated[bool, Field(strict=True, description=(
        "also return the last step's contact points and who solved each (the viewer draws them)"))] = False
    actions: Actions | None = None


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
    state_hash: str = Field(description="a hash of everything the next step depends on: equal hashes, equal "
                                        "continuations (the step count aside)")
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
    passes: int | None = Field(None, description="a certified world: contact passes run, summed over the steps")
    uncertified: int | None = Field(None, description="a certified world: arbiters left uncertified at the "
                                                      "pass cap, summed over the steps")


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


WorldsCreated.model_rebuild()


# ------------------------------------------------------------------ batches


class BatchItem(Request):
    world_id: Annotated[str, Field(min_length=1, max_length=64)]
    steps: Steps = 1
    expected_step: ExpectedStep | None = None
    actions: Actions | None = None


class BatchRequest(Request):
    items: Annotated[list[BatchItem], Field(min_length=1, max_length=MAX_BATCH_ITEMS, description=(
        "one per world, each world at most once; at most the server's max_batch_items"))]


class BatchResult(BaseModel):
    world_id: str
    status: int = Field(description="what a single step request for this item would have answered")
    result: WorldStepped | None = Field(None, description="the stepped world, when status is 200")
    error: ErrorResponse | None = Field(None, description="why not, otherwise; no other item is affected")


class BatchStepped(BaseModel):
    results: list[BatchResult] = Field(description="one per item, in the request's order")
    elapsed_ms: float = Field(description="time spent stepping, all items together, excluding HTTP")
    work: int = Field(description="work spent, all items together, within one request's max_request_work")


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


class ShardReadiness(BaseModel):
    shard: str
    ready: bool
    model_version: str | None
    worlds: int


class Readiness(BaseModel):
    ready: bool
    model_version: str | None = Field(description="the active model (sharded: every shard's, if they agree)")
    worlds: int
    max_worlds: int
    reasons: list[str] = Field(description="why not ready; empty when ready")
    shard: str | None = Field(None, description="a shard's own /readyz: its id")
    shards: list[ShardReadiness] | None = Field(None, description="the ingress's /readyz: each shard's")
