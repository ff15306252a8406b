"""Wire types. Inputs forbid unknown fields, so a typo is a 422 rather than a silent default."""

from __future__ import annotations

import json
import re
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

Role = Literal["admin", "trainer", "labeler", "teacher"]
Choice = Literal["left", "right", "equal", "skip"]
Outcome = Literal["first", "second", "equal", "skip"]
QueryStatus = Literal["pending", "ready", "assigned", "labeled", "expired", "withdrawn"]
RunStatus = Literal["running", "finished", "failed", "stopped"]

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9 _.:@+-]*$")
MAX_JSON_CHARS = 64_000
DB_INT_MAX = 2**31 - 1  # the largest value an INTEGER column holds on PostgreSQL (ids, steps)
DbId = Annotated[int, Field(ge=1, le=DB_INT_MAX)]


def _check_name(value: str) -> str:
    if ".." in value or not _NAME_RE.fullmatch(value):
        raise ValueError(
            "must start with a letter or digit and use only letters, digits, spaces and _ . : @ + - "
            "(no slashes, no '..')"
        )
    return value


def _check_no_control(value: str) -> str:
    if any(ord(c) < 0x20 or ord(c) == 0x7F for c in value):
        raise ValueError("must not contain control characters")
    return value


def _check_json_size(value: dict[str, Any]) -> dict[str, Any]:
    try:
        encoded = json.dumps(value, allow_nan=False)
    except ValueError as exc:
        raise ValueError("must be JSON without NaN or infinity") from exc
    if len(encoded) > MAX_JSON_CHARS:
        raise ValueError(f"too large: {len(encoded)} characters encoded, at most {MAX_JSON_CHARS}")
    return value


MAX_INSTRUCTIONS_CHARS = 10_000
# a raw HTML tag, comment or declaration: `<` then at once a letter, `/`, `!` or `?` (as a browser
# reads a tag; `a < b` is no tag, and stays text)
_HTML_TAG_RE = re.compile(r"<[A-Za-z/!?]")


def _check_instructions(value: str) -> str:
    """Labelling instructions: Markdown without HTML, not blank, at most MAX_INSTRUCTIONS_CHARS."""
    if not value.strip():
        raise ValueError("must not be empty: say what the people labelling should prefer")
    if len(value) > MAX_INSTRUCTIONS_CHARS:
        raise ValueError(f"too long: {len(value)} characters, at most {MAX_INSTRUCTIONS_CHARS}")
    if any((ord(c) < 0x20 and c not in "\n\r\t") or ord(c) == 0x7F for c in value):
        raise ValueError("must not contain control characters (other than line breaks and tabs)")
    tag = _HTML_TAG_RE.search(value)
    if tag is not None:
        raise ValueError(
            f"instructions are Markdown without HTML: found {value[tag.start() : tag.start() + 20]!r}; "
            "write the text without tags (for a literal '<', put a space after it or use `code`)"
        )
    return value


Name = Annotated[str, Field(min_length=1, max_length=64), AfterValidator(_check_name)]
LongName = Annotated[str, Field(min_length=1, max_length=128), AfterValidator(_check_name)]
JsonObject = Annotated[dict[str, Any], AfterValidator(_check_json_size)]
Instructions = Annotated[str, AfterValidator(_check_instructions)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
MetricName = Annotated[str, Field(min_length=1, max_length=64), AfterValidator(_check_no_control)]


class Input(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Output(BaseModel):
    model_config = ConfigDict(from_attributes=True)


# annotators


class AnnotatorCreate(Input):
    name: Name
    role: Role


class AnnotatorPublic(Output):
    id: int
    name: str
    role: Role
    created_at: datetime
    revoked_at: datetime | None = None


class AnnotatorCreated(AnnotatorPublic):
    token: str = Field(description="The plain token. It is shown only here; the service keeps its hash.")


class Whoami(AnnotatorPublic):
    pass


class SessionCreate(Input):
    token: str = Field(min_length=1, max_length=200, description="The token to log in with.")


# runs and metrics


class RunCreate(Input):
    env: LongName
    method: Name
    name: LongName | None = None
    config: JsonObject = Field(default_factory=dict)
    labels_per_query: int = Field(1, ge=1, le=20, description="How many annotators label each query.")
    max_skips: int | None = Field(None, ge=1, le=100, description="Skips after which a query is final.")
    task_reward: bool = Field(
        True,
        description="False: a behaviour taught with no reward. Only people label it "
        "(scripted teachers are refused) and no true rewards are taken for it.",
    )
    instructions: Instructions | None = Field(
        None,
        description="What the people labelling are asked to teach: Markdown without HTML, at most "
        f"{MAX_INSTRUCTIONS_CHARS} characters. Given, the run's instructions start at version 1; left out, "
        "the run has none (version 0) until an admin sets them.",
    )


class RunUpdate(Input):
    status: RunStatus


class InstructionsIn(Input):
    instructions: Instructions = Field(description="The new text: Markdown without HTML.")
    version: int | None = Field(
        None,
        ge=0,
        le=DB_INT_MAX,
        description="The version this edit replaces: a 409 if the run's is another "
        "by now (someone else edited them meanwhile). Left out, the edit replaces whatever is there.",
    )


class InstructionsPublic(BaseModel):
    run_id: int
    instructions: str | None
    version: int = Field(description="0 while the run has none; 1 when first given; one more at each edit.")


class InstructionsVersionPublic(BaseModel):
    version: int
    instructions: str = Field(description="The text of this version, as given.")
    author_id: int | None = Field(None, description="The admin who edited it in; null for the run's first text.")
    created_at: datetime | None = Field(
        None, description="When it was given; null for a version kept by migration 0010 from an earlier edit."
    )


class InstructionsHistory(InstructionsPublic):
    versions: list[InstructionsVersionPublic] = Field(
        description="Every kept version, oldest first: the text a label's `instructions_version` was given under."
    )


class RunPublic(Output):
    id: int
    name: str
    env: str
    method: str
    status: str
    config: dict[str, Any]
    labels_per_query: int
    max_skips: int
    task_reward: bool = True
    instructions: str | None = Field(None, description="What the people labelling are asked to teach (Markdown).")
    instructions_version: int = Field(0, description="0 while the run has none; one more at each edit.")
    created_at: datetime
    n_batches: int = 0
    n_queries: int = 0
    n_labeled: int = 0
    n_skipped_out: int = Field(0, description="Of n_labeled: made final by skips, with no other answer.")
    n_labels: int = 0
    n_withdrawn: int = Field(
        0,
        description="Of n_queries: withdrawn by a later batch before anyone was handed "
        "them; the trainer's budget got them back.",
    )
    progress_step: int | None = Field(None, description="The env step the trainer last reported (PUT .../progress).")
    progress_updates: int | None = Field(None, description="The SAC updates the trainer last reported.")
    progress_at: datetime | None = None


class ProgressIn(Input):
    step: int = Field(ge=0, le=DB_INT_MAX, description="Env steps taken so far.")
    updates: int = Field(ge=0, le=DB_INT_MAX, description="Policy (SAC) updates made so far.")


class ProgressPublic(BaseModel):
    run_id: int
    step: int
    updates: int
    at: datetime


class EvaluationPublic(BaseModel):
    """A video of the run's policy at one evaluation (one deterministic episode)."""

    id: int
    run_id: int
    step: int = Field(description="Env steps the run had taken.")
    queries: int = Field(description="Queries asked by then.")
    labels: int = Field(description="Labels the reward had been trained on by then.")
    video: str = Field(description="Signed URL of the MP4 or WebM.")
    created_at: datetime


class MetricsIn(Input):
    step: int = Field(ge=0, le=DB_INT_MAX)
    values: dict[MetricName, FiniteFloat] = Field(min_length=1, max_length=200)


class MetricPoint(Output):
    step: int
    name: str
    value: float


class MetricsAccepted(BaseModel):
    stored: int


# batches, queries, segments


class SegmentIn(Input):
    start_step: int = Field(ge=0, le=DB_INT_MAX)
    length: int = Field(ge=1, le=10_000)
    episode: int | None = Field(None, ge=0, le=DB_INT_MAX)
    true_rewards: list[FiniteFloat] | None = None

    @model_validator(mode="after")
    def _rewards_match_length(self) -> SegmentIn:
        if self.true_rewards is not None and len(self.true_rewards) != self.length:
            raise ValueError(f"true_rewards has {len(self.true_rewards)} values for a segment of length {self.length}")
        return self


class SegmentPublic(Output):
    start_step: int
    length: int
    episode: int | None = None
    true_rewards: list[float] | None = None


class VideoMeta(Input):
    """How both videos of a query were made: one frame per step of its segments."""

    width: int = Field(ge=16, le=4096)
    height: int = Field(ge=16, le=4096)
    fps: float = Field(gt=0, le=240)
    frames: int = Field(ge=1, le=10_000)


class QueryIn(Input):
    segments: list[SegmentIn] = Field(min_length=2, max_length=2)
    selection: JsonObject = Field(default_factory=dict)
    video: VideoMeta | None = None
    reference_step_reward: FiniteFloat | None = Field(
        None,
        description="Mean true reward per step of recent episodes: scripted teachers scale their skip and "
        "equal thresholds by it. Returned only to teacher and admin callers.",
    )


class BatchCreate(Input):
    queries: list[QueryIn] = Field(min_length=1, max_length=1000)
    step: int | None = Field(
        None,
        ge=0,
        le=DB_INT_MAX,
        description="The env step at which the pairs were selected: "
        "each label's age in steps counts from it. It also becomes the run's progress.",
    )
    updates: int | None = Field(
        None, ge=0, le=DB_INT_MAX, description="The SAC updates made when the pairs were selected."
    )
    withdraw_superseded: bool = Field(
        False,
        description="Withdraw the run's earlier queries that nobody has been "
        "handed yet (pending or ready, never leased): they take no labels any more.",
    )


class Videos(BaseModel):
    left: str | None = Field(None, description="URL of the left video (segments[0]).")
    right: str | None = Field(None, description="URL of the right video (segments[1]).")


class LabelPublic(Output):
    id: int
    query_id: int
    batch_id: int
    run_id: int
    annotator: str
    annotator_id: int
    source: Literal["human", "scripted"]
    choice: Choice
    outcome: Outcome
    swapped: bool
    response_ms: int | None = None
    created_at: datetime
    age_steps: int | None = Field(
        None,
        description="Env steps the trainer took between selecting the pair and "
        "this answer (by its last progress report); null when it sent no step.",
    )
    age_updates: int | None = Field(None, description="SAC updates between selecting the pair and this answer.")
    age_s: float | None = Field(None, description="Seconds between the batch's post and this answer.")
    instructions_version: int = Field(
        0, description="The version of the run's instructions this answer was given under (0: the run had none)."
    )


class QueryPublic(BaseModel):
    id: int
    batch_id: int
    run_id: int
    status: QueryStatus
    segments: list[SegmentPublic]
    videos: Videos
    video: VideoMeta | None = None
    selection: dict[str, Any] = Field(default_factory=dict)
    reference_step_reward: float | None = None
    n_labels: int = 0
    n_skips: int = 0
    labels: list[LabelPublic] = Field(default_factory=list)


class AssignedQuery(BaseModel):
    """What `next` hands an annotator: segments and videos in the order they are shown."""

    id: int
    batch_id: int
    run_id: int
    status: QueryStatus
    segments: list[SegmentPublic]
    videos: Videos
    video: VideoMeta | None = None
    reference_step_reward: float | None = Field(None, description="Only for teacher and admin callers.")
    lease_expires_at: datetime
    assignment_id: int
    instructions: str | None = Field(
        None,
        description="The run's instructions (Markdown without HTML), shown above the pair; null when the run has none.",
    )
    instructions_version: int = Field(0, description="Their version: send it back with the label.")


class BatchPublic(BaseModel):
    id: int
    run_id: int
    index: int
    status: str
    created_at: datetime
    closed_at: datetime | None = None
    n_queries: int
    n_labeled: int
    n_skipped_out: int = Field(0, description="Of n_labeled: made final by skips, with no other answer.")
    n_withdrawn: int = Field(0, description="Of n_queries: withdrawn by a later batch.")
    step: int | None = None
    updates: int | None = None
    withdrew: list[int] = Field(
        default_factory=list,
        description="Queries of earlier batches that this batch's post withdrew (`withdraw_superseded`).",
    )
    queries: list[QueryPublic] = Field(default_factory=list)


# labels


class AnnotatorStats(BaseModel):
    annotator_id: int
    name: str
    source: str
    labels: int
    median_response_ms: int | None = Field(description="Median time from `next` to the label.")
    left_share: float | None = Field(
        description="Share of 'left' among this annotator's left/right answers (position bias)."
    )
    agreement: float | None = Field(
        description="Share of strict answers that name the segment with the larger true return."
    )
    judged: int = Field(description="Strict answers on pairs whose true returns are known and differ.")


class RunStats(BaseModel):
    run_id: int
    labels: int
    choices: dict[str, int]
    annotators: list[AnnotatorStats]


class AgeSummary(BaseModel):
    labels: int = Field(description="Labels whose age is known.")
    mean: float | None = None
    median: float | None = None
    p90: float | None = None


class PacePoint(BaseModel):
    at: datetime
    asked: int = Field(description="Queries asked so far, withdrawn ones not counted.")
    labels: int = Field(description="Labels given so far.")


class AgePoint(BaseModel):
    at: datetime
    step: int | None = Field(None, description="The trainer's env step when the answer came.")
    age_steps: int | None = None
    age_s: float | None = None


class RunPace(BaseModel):
    """How fast a run asks and is answered, and how old its queries are when answered."""

    run_id: int
    asked: int = Field(description="Queries asked, withdrawn ones not counted.")
    answered: int = Field(description="Queries with a final label.")
    unanswered: int = Field(description="Queries still waiting for a final label (not expired or withdrawn).")
    withdrawn: int
    labels: int
    window_s: int = Field(description="The recent window asked for, in seconds up to now.")
    recent_window_s: float = Field(
        description="The seconds the recent rates are over: the window, or the run's "
        "life so far where that is shorter (a run a minute old is not divided by ten)."
    )
    ask_per_min: float | None = Field(description="Queries asked per minute, from the first batch to the last event.")
    answer_per_min: float | None = Field(description="Labels per minute over the same span.")
    recent_ask_per_min: float = Field(description="Queries asked per minute over the recent window.")
    recent_answer_per_min: float = Field(description="Labels per minute over the recent window.")
    age_steps: AgeSummary
    age_updates: AgeSummary
    age_s: AgeSummary
    progress_step: int | None = None
    progress_at: datetime | None = None
    timeline: list[PacePoint] = Field(
        description="Queries asked and labels given so far, at each batch and label "
        "(evenly thinned to at most 300 points, the last one kept)."
    )
    ages: list[AgePoint] = Field(description="Each label's age (thinned likewise).")


class RunWaiting(BaseModel):
    run_id: int
    name: str
    env: str
    ready: int


class Waiting(BaseModel):
    ready: int = Field(description="Queries the caller could be given now (in the run asked for, if any).")
    runs: list[RunWaiting] = Field(
        default_factory=list,
        description="Running runs (and any with queries waiting), "
        "with what the caller could be given in each: for picking a run to label.",
    )


class LabelIn(Input):
    choice: Choice
    response_ms: int | None = Field(None, ge=0, le=86_400_000)
    instructions_version: int | None = Field(
        None,
        ge=0,
        le=DB_INT_MAX,
        description="The version of the instructions the pair was shown with (as "
        "`next` gave it). The label records it; left out, the run's current version. A version the run has "
        "not reached is a 422.",
    )


class LabelFeed(BaseModel):
    labels: list[LabelPublic]
    next_after: int = Field(description="Pass as `after` to read on from here.")


# errors, as the OpenAPI document declares them


class Error(BaseModel):
    """Every error answer but a malformed request's: what went wrong, in words."""

    detail: str


class ValidationIssue(BaseModel):
    loc: list[str | int] = Field(description="Where: `body`, `query`, `path` or `header`, then the field's path.")
    msg: str
    type: str
    input: Any = None
    ctx: dict[str, Any] | None = None


class ValidationFailed(BaseModel):
    """A malformed request (422): FastAPI's list of problems, or one sentence (an empty upload)."""

    detail: list[ValidationIssue] | str


ERROR_DESCRIPTIONS = {
    401: "No token or session, an unknown or revoked one, or an Authorization header that is not 'Bearer <token>'.",
    403: "The caller's role may not do this, the run belongs to another trainer, or the video link is invalid.",
    404: "No row with that id.",
    409: "The request conflicts with the current state (see `detail`).",
    410: "The video was pruned after its query was final (`rlhf media prune`).",
    413: "The video is larger than the service takes.",
    415: "The body is not an MP4 or WebM video, or does not match its Content-Type.",
    422: "The request is malformed: a parameter or the body fails validation.",
    503: "The database is unavailable or overloaded; retry after `Retry-After` seconds.",
    507: "The video could not be stored (disk full or similar).",
}


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The `responses=` entries for the error answers a route can give, each `{"detail": ...}`."""
    return {
        code: {"model": ValidationFailed if code == 422 else Error, "description": ERROR_DESCRIPTIONS[code]}
        for code in codes
    }


# the OpenAPI description of a video upload's body (MP4 or WebM bytes) and its error answers
VIDEO_UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "content": {t: {"schema": {"type": "string", "format": "binary"}} for t in ("video/mp4", "video/webm")},
    }
}
VIDEO_UPLOAD_ERRORS = error_responses(401, 403, 404, 409, 413, 415, 422, 503, 507)
