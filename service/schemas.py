"""Request and response schemas. Arrays arrive as numpy (msgpack) or nested lists (JSON) and leave
validation as numpy arrays of the wire dtype; the response models document what the service returns
(responses are built as plain dicts so that msgpack can carry their arrays as binary)."""

from __future__ import annotations

import itertools
from typing import Annotated, Any

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PlainValidator,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    ValidationInfo,
    WithJsonSchema,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from .errors import error_item, field_problem

# Whitespace as both readers of the schema count it: Python's str.isspace() (\x1c-\x1f and \x85 too)
# and JSON Schema's ECMA \s (\ufeff too). A plain \S would let a schema-valid "\x1f" fail the server.
WHITESPACE = "\t\n\v\f\r\x1c\x1d\x1e\x1f \x85\xa0\u1680" + "".join(map(chr, range(0x2000, 0x200b))) + \
    "\u2028\u2029\u202f\u205f\u3000\ufeff"
# a pattern is searched, not anchored: at least one character that is not whitespace
NOT_BLANK = "[^" + "".join(f"\\u{ord(c):04x}" for c in WHITESPACE) + "]"


def is_blank(text: str) -> bool:
    return not text.strip(WHITESPACE)


REQUEST_ID_PATTERN = r"^[A-Za-z0-9_.:\-]{1,128}$"


def _number_array(value: Any, ndim: int, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError) as e:  # ragged nested lists
        raise PydanticCustomError("array", f"must be a rectangular {what} array of numbers") from e
    if arr.dtype.kind not in "biuf":
        raise PydanticCustomError("array", f"must be a {what} array of numbers, got dtype {arr.dtype}")
    if arr.ndim != ndim:
        raise PydanticCustomError("array", f"must be a {what} array ({ndim} dimensions), got shape {list(arr.shape)}")
    if isinstance(value, list) and _holds_bool(value, ndim):  # numpy would read true as 1
        raise PydanticCustomError("array", f"must be a {what} array of numbers, got a boolean")
    return arr


def _holds_bool(nested: list, ndim: int) -> bool:
    """Whether a rectangular nested list of depth `ndim` holds a bool among its numbers."""
    items = iter(nested)
    for _ in range(ndim - 1):
        items = itertools.chain.from_iterable(items)
    return any(type(x) is bool for x in items)


def _finite_float32(value: Any, ndim: int, what: str, info: ValidationInfo | None = None) -> np.ndarray:
    """A float32 array; with `max_abs_value` in the validation context, one whose numbers as sent lie
    within it (float32 would round 1000000.0000001 onto a bound of 1e6)."""
    arr = _number_array(value, ndim, what)
    if arr.dtype.kind == "b":  # a typed (msgpack) bool array
        raise PydanticCustomError("array", f"must be a {what} array of numbers, got booleans")
    bound = (info.context or {}).get("max_abs_value") if info is not None else None
    beyond = np.argwhere(np.abs(arr.astype(np.float64)) > bound) if bound is not None else ()
    if len(beyond):
        raise PydanticCustomError("bound", f"values must lie within +-{bound:g}, first beyond at index "
                                           f"{[int(i) for i in beyond[0]]}")
    with np.errstate(over="ignore"):
        out = arr.astype(np.float32)
    bad = ~np.isfinite(out)
    if bad.any():
        where = [int(i) for i in np.argwhere(bad)[0]]
        raise PydanticCustomError("finite", f"contains NaN or Inf (or a value beyond float32), first at index {where}")
    return out


def _image(value: Any) -> np.ndarray:
    arr = _number_array(value, 3, "[H,W,3] uint8")
    # JSON numbers carry no type: 200.0 is the integer 200 (as JSON Schema says) and 200.5 no pixel; a typed
    # (msgpack) array must have an integer dtype
    whole = (not isinstance(value, np.ndarray) and arr.dtype.kind == "f"
             and bool(np.all(np.isfinite(arr) & (arr == np.round(arr)))))
    if arr.dtype.kind not in "ui" and not whole:
        raise PydanticCustomError("dtype", f"must hold uint8 pixel values 0..255, got dtype {arr.dtype}")
    if arr.shape[-1] != 3:
        raise PydanticCustomError("array", f"must be [H,W,3] (RGB), got shape {list(arr.shape)}")
    if arr.dtype != np.uint8 and arr.size and (arr.min() < 0 or arr.max() > 255):
        raise PydanticCustomError("range", "pixel values must be within 0..255")
    return arr.astype(np.uint8, copy=False)


def _nested(depth: int, description: str, items: dict) -> dict:
    schema: dict = items
    for _ in range(depth):
        schema = {"type": "array", "items": schema}
    return {**schema, "description": description}


_NUM = {"type": "number"}
Plans = Annotated[np.ndarray, PlainValidator(lambda v, info: _finite_float32(v, 3, "[N,T,A]", info)),
                  WithJsonSchema(_nested(3, "plans [N,T,A], float32, the robot's action space", _NUM))]
Vector = Annotated[np.ndarray, PlainValidator(lambda v, info: _finite_float32(v, 1, "[D]", info)),
                   WithJsonSchema(_nested(1, "proprio [D], float32, robot units", _NUM))]
Image = Annotated[np.ndarray, PlainValidator(_image),
                  WithJsonSchema(_nested(3, "image [H,W,3] uint8 RGB",
                                         {"type": "integer", "minimum": 0, "maximum": 255}))]
Matrix = Annotated[Any, WithJsonSchema(_nested(2, "[T,A] float32", _NUM))]
Latents = Annotated[Any, WithJsonSchema(_nested(2, "[n_states, D] float32", _NUM))]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True, populate_by_name=True)


class Observation(_Strict):
    images: dict[StrictStr, Image] = Field(description="camera name -> [H,W,3] uint8 image")
    proprio: Vector


class ReturnFlags(_Strict):
    plans: StrictBool = Field(True, description="include each candidate's plan")
    latents: StrictBool = Field(False, description="include each candidate's latent states [16, D]")


class SteerReturnFlags(ReturnFlags):
    narrations: StrictBool = Field(
        False, description="decode every candidate's narration with the narrator's LM and judge that text. "
        "Without it, a bundle whose narrator has a readout answers from what decides the choice: each "
        "candidate is narrated by its likeliest outcome and its p_success is its chance of fulfilling the "
        "task over the outcomes it foresees (nothing decoded; several times faster on a CPU). Bundles "
        "without a readout always decode.")


class _Request(_Strict):
    deadline_ms: float | None = Field(None, gt=0, allow_inf_nan=False,
                                      description="answer within this many ms or get 504")
    request_id: str | None = Field(None, pattern=REQUEST_ID_PATTERN,
                                   description="echoed back (over HTTP the X-Request-Id header wins)")


def _utf8(v: str) -> str:
    """JSON may carry lone surrogates ("\\ud800"), which no tokenizer or UTF-8 encoder takes."""
    try:
        v.encode("utf-8")
    except UnicodeEncodeError as e:
        raise PydanticCustomError("utf8", "must be valid Unicode (no lone surrogates)") from e
    return v


class _Task(_Request):
    task: StrictStr = Field(min_length=1, description="the task description the plan must fulfil")

    @field_validator("task")
    @classmethod
    def _not_blank(cls, v: str) -> str:
        if is_blank(v):
            raise PydanticCustomError("blank", "must not be blank")
        return _utf8(v)


def _integral(v: Any) -> Any:
    """JSON's 4.0 is the integer 4 (JSON Schema's "integer" says so); 4.5, "4" and true stay refused."""
    return int(v) if isinstance(v, float) and v.is_integer() else v


class EpisodeStep(_Strict):
    narration: Annotated[StrictStr, AfterValidator(_utf8)] = Field(
        min_length=1, description="what the executed step does, as the answer that chose it narrated it")
    progress: Annotated[StrictFloat, Field(ge=0.0, le=1.0)] | None = Field(
        None, description="how far along the task the episode stood after this step (0 to 1), from the bundle's "
                          "progress table; absent where the bundle has none")


class Episode(_Strict):
    """The episode so far, as the last answer returned it (service/episode.py)."""

    steps: list[EpisodeStep] = Field(default_factory=list, description="the steps executed so far under this "
                                     "task, oldest first: each one the chosen plan of an earlier answer")
    signature: str | None = Field(None, pattern=r"^[0-9a-f]{64}$",
                                  description="the service's signature of the steps under this task and bundle; "
                                              "required once there are steps (a new episode's is not read)")


EPISODE_DOC = ("the episode so far: send {} to start one, then the episode of each answer with the next "
               "request (after executing its chosen plan); leave it out for a decision on its own")


class SteerRequest(_Task):
    observation: Observation
    plans: Plans
    k: Annotated[StrictInt, Field(ge=1), BeforeValidator(_integral)] | None = Field(
        None, description="number of modes (default in /info)")
    episode: Episode | None = Field(None, description=EPISODE_DOC)
    return_: SteerReturnFlags = Field(default_factory=SteerReturnFlags, alias="return")


class NarrateRequest(_Request):
    observation: Observation
    plans: Plans
    return_: ReturnFlags = Field(default_factory=ReturnFlags, alias="return")


class VerifyRequest(_Task):
    observation: Observation | None = None
    plans: Plans | None = None
    narrations: list[Annotated[StrictStr, AfterValidator(_utf8)]] | None = Field(
        None, min_length=1, description="judge these instead of imagining plans")

    @model_validator(mode="after")
    def _one_source(self) -> VerifyRequest:
        with_plans = self.observation is not None or self.plans is not None
        if with_plans == (self.narrations is not None):
            raise PydanticCustomError("source", "give either observation + plans, or narrations")
        if with_plans and (self.observation is None or self.plans is None):
            raise PydanticCustomError("source", "observation and plans go together")
        return self


REQUESTS: dict[str, type[_Request]] = {"steer": SteerRequest, "narrate": NarrateRequest, "verify": VerifyRequest}


def validate_request(endpoint: str, body: Any, max_abs_value: float | None = None) -> _Request:
    """Body (decoded) -> request model; pydantic errors become one 422 naming every bad field (plans and
    proprio values beyond +-max_abs_value among them)."""
    if not isinstance(body, dict):
        raise field_problem(422, [error_item(["body"], "must be an object")])
    try:
        return REQUESTS[endpoint].model_validate(body, context={"max_abs_value": max_abs_value})
    except ValidationError as e:
        raise field_problem(422, [error_item(["body", *err["loc"]], err["msg"])
                                  for err in e.errors(include_url=False)]) from None


# ---------------------------------------------------------------- responses (documentation + tests)


class Timings(BaseModel):
    queue: float
    aggregate: float = 0.0
    world_model: float = 0.0
    narrate: float = 0.0
    verify: float = 0.0
    total: float


class BatchInfo(BaseModel):
    size: int = Field(description="requests in the batch this one ran in")
    candidates: int = Field(description="plans imagined and narrated in that batch")


REQUIREMENTS_DOC = ("the requirements the verifier checked, in the task's own words (one clause each; the "
                    "whole task when it reads the task whole)")
VIOLATED_DOC = "the requirement judged violated (the lowest-scored one) when ok is false, else null"


class Candidate(BaseModel):
    plan: Matrix | None = None
    members: list[int] = Field(description="indices of the input plans in this mode")
    narration: str
    score: float = Field(description="the verifier's choice probability")
    p_success: float = Field(description="the failure monitor's probability that this plan fulfils the task: "
                             "its lowest over the requirements")
    ok: bool = Field(description="p_success >= abstain_threshold")
    requirements: list[str] = Field(description=REQUIREMENTS_DOC)
    violated: str | None = Field(description=VIOLATED_DOC)
    progress: float | None = Field(None, description="in an episode, with a bundle progress table: how far along "
                                   "the task this plan's step would leave the episode (0 to 1); the choice takes "
                                   "the acceptable plan that advances it most")
    latents: Latents | None = None


class SteerResponse(BaseModel):
    request_id: str
    chosen: int = Field(description="index into candidates of the plan to execute (best even when abstaining)")
    plan: Matrix
    candidates: list[Candidate]
    abstain: bool = Field(description="no candidate is judged acceptable: the robot should not execute")
    threshold: float
    episode: Episode | None = Field(None, description="with an episode in the request: it with the chosen "
                                    "step appended (unchanged when abstaining), for the next request")
    timings_ms: Timings
    batch: BatchInfo
    bundle: str


class NarrateResponse(BaseModel):
    request_id: str
    narrations: list[str]
    latents: list[Latents] | None = None
    timings_ms: Timings
    batch: BatchInfo
    bundle: str


class VerifyResult(BaseModel):
    ok: bool
    p_success: float
    narration: str
    requirements: list[str] = Field(description=REQUIREMENTS_DOC)
    violated: str | None = Field(description=VIOLATED_DOC)


class VerifyResponse(BaseModel):
    request_id: str
    results: list[VerifyResult]
    threshold: float
    timings_ms: Timings
    batch: BatchInfo
    bundle: str


class ErrorItem(BaseModel):
    loc: list[str | int]
    msg: str


class ProblemDoc(BaseModel):
    type: str
    title: str
    status: int
    detail: str
    errors: list[ErrorItem] = []
    instance: str | None = None
    request_id: str | None = None
