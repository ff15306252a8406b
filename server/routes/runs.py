"""Runs, their metrics, batches, label feed and export."""

from __future__ import annotations

import hashlib
import json
from typing import Annotated

from fastapi import APIRouter, Header, Path, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse

from .. import repository as repo
from .. import schemas, views
from ..deps import AdminDep, AnyRoleDep, Id, MediaDep, ReadSession, SettingsDep, TrainerDep, WriteSession
from ..media import read_video
from ..models import utcnow
from ..schemas import error_responses

router = APIRouter(prefix="/api/v1/runs", tags=["runs"])

# the error answers of a route that reads one of the caller's runs by id
RUN_ERRORS = error_responses(401, 403, 404, 422, 503)


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=schemas.RunPublic,
    responses=error_responses(401, 403, 422, 503),
)
def create_run(data: schemas.RunCreate, caller: TrainerDep, session: WriteSession, settings: SettingsDep):
    run = repo.create_run(session, caller, data, settings.max_skips_per_query)
    session.commit()
    return repo.run_public(session, [run])[0]


@router.get("", response_model=list[schemas.RunPublic], responses=error_responses(401, 403, 503))
def list_runs(caller: TrainerDep, session: ReadSession):
    return repo.run_public(session, repo.list_runs(session, caller))


@router.get("/{run_id}", response_model=schemas.RunPublic, responses=RUN_ERRORS)
def get_run(run_id: Id, caller: TrainerDep, session: ReadSession):
    return repo.run_public(session, [repo.get_run(session, caller, run_id)])[0]


@router.patch("/{run_id}", response_model=schemas.RunPublic, responses=RUN_ERRORS)
def update_run(run_id: Id, data: schemas.RunUpdate, caller: TrainerDep, session: WriteSession):
    run = repo.get_run(session, caller, run_id, lock="update")
    repo.set_run_status(session, run, data.status)
    session.commit()
    return repo.run_public(session, [run])[0]


@router.put(
    "/{run_id}/instructions",
    response_model=schemas.InstructionsPublic,
    responses=error_responses(401, 403, 404, 409, 422, 503),
)
def put_instructions(run_id: Id, data: schemas.InstructionsIn, caller: AdminDep, session: WriteSession):
    """New labelling instructions (Markdown without HTML): the run's version goes up by one, and
    the pairs handed out from now on show them. Refused input (empty, too long, HTML) changes nothing."""
    run = repo.get_run(session, caller, run_id, lock="update")
    repo.set_instructions(session, run, data.instructions, data.version, author_id=caller.id)
    answer = schemas.InstructionsPublic(run_id=run.id, instructions=run.instructions, version=run.instructions_version)
    session.commit()
    return answer


@router.get("/{run_id}/instructions", response_model=schemas.InstructionsHistory, responses=RUN_ERRORS)
def get_instructions(run_id: Id, caller: TrainerDep, session: ReadSession):
    """The run's instructions now and every version they have had, oldest first: what a label's
    `instructions_version` was given under."""
    run = repo.get_run(session, caller, run_id)
    return instructions_history(session, run)


def instructions_history(session, run) -> schemas.InstructionsHistory:
    versions = repo.instructions_history(session, run.id)
    return schemas.InstructionsHistory(
        run_id=run.id,
        instructions=run.instructions,
        version=run.instructions_version,
        versions=[
            schemas.InstructionsVersionPublic(
                version=v.version, instructions=v.text, author_id=v.author_id, created_at=v.created_at
            )
            for v in versions
        ],
    )


@router.put(
    "/{run_id}/progress", response_model=schemas.ProgressPublic, responses=error_responses(401, 403, 404, 409, 422, 503)
)
def put_progress(run_id: Id, data: schemas.ProgressIn, caller: TrainerDep, session: WriteSession):
    """Where the trainer is (env steps, SAC updates): each label records its query's age from it."""
    run = repo.get_run(session, caller, run_id, lock="update")  # its status, then the report
    now = utcnow()
    repo.set_progress(session, run, data.step, data.updates, now)
    session.commit()
    return schemas.ProgressPublic(run_id=run.id, step=data.step, updates=data.updates, at=now)


@router.post(
    "/{run_id}/metrics",
    status_code=status.HTTP_201_CREATED,
    response_model=schemas.MetricsAccepted,
    responses=RUN_ERRORS,
)
def post_metrics(run_id: Id, data: schemas.MetricsIn, caller: TrainerDep, session: WriteSession):
    run = repo.get_run(session, caller, run_id)
    stored = repo.add_metrics(session, run, data)
    session.commit()
    return schemas.MetricsAccepted(stored=stored)


@router.get("/{run_id}/metrics", response_model=list[schemas.MetricPoint], responses=RUN_ERRORS)
def get_metrics(
    run_id: Id,
    caller: TrainerDep,
    session: ReadSession,
    name: Annotated[list[schemas.MetricName] | None, Query(description="Only these metric names.")] = None,
):
    run = repo.get_run(session, caller, run_id)
    return [schemas.MetricPoint.model_validate(m) for m in repo.list_metrics(session, run, name)]


@router.post(
    "/{run_id}/batches",
    status_code=status.HTTP_201_CREATED,
    response_model=schemas.BatchPublic,
    responses={
        200: {"description": "A retry with the same Idempotency-Key: the batch made the first time."},
        **error_responses(401, 403, 404, 409, 422, 503),
    },
)
def create_batch(
    run_id: Id,
    data: schemas.BatchCreate,
    caller: TrainerDep,
    session: WriteSession,
    media: MediaDep,
    settings: SettingsDep,
    response: Response,
    idempotency_key: Annotated[str | None, Header(max_length=64, min_length=1)] = None,
):
    run = repo.get_run(session, caller, run_id, lock="update")  # checked under the lock: a run being finished
    if run.status != "running":  # gets no batch after its close
        raise repo.Conflict(f"run {run_id} is {run.status}: it takes no new batches")
    batch, created = repo.create_batch(session, run, data, idempotency_key)
    withdrew = repo.withdrew(session, [batch.id])[batch.id]
    session.commit()
    if not created:
        response.status_code = status.HTTP_200_OK
    now = utcnow()
    queries = [views.query_public(q, caller, media, settings.media_url_ttl_s, now) for q in batch.queries]
    return views.batch_public(batch, repo.loaded_batch_counts(batch), queries, withdrew)


@router.get("/{run_id}/batches", response_model=list[schemas.BatchPublic], responses=RUN_ERRORS)
def list_batches(run_id: Id, caller: TrainerDep, session: ReadSession):
    run = repo.get_run(session, caller, run_id)
    batches = repo.list_batches(session, run)
    ids = [b.id for b in batches]
    counts, withdrew = repo.batch_counts(session, ids), repo.withdrew(session, ids)
    return [views.batch_public(b, counts[b.id], withdrew=withdrew[b.id]) for b in batches]


@router.get("/{run_id}/labels", response_model=schemas.LabelFeed, responses=RUN_ERRORS)
def label_feed(
    run_id: Id,
    caller: TrainerDep,
    session: ReadSession,
    after: Annotated[
        int, Query(ge=0, le=schemas.DB_INT_MAX, description="Return labels with id greater than this.")
    ] = 0,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
):
    run = repo.get_run(session, caller, run_id)
    labels = repo.label_feed(session, run, after, limit)
    return schemas.LabelFeed(
        labels=[views.label_public(x) for x in labels], next_after=labels[-1].id if labels else after
    )


@router.get("/{run_id}/stats", response_model=schemas.RunStats, responses=RUN_ERRORS)
def run_stats(run_id: Id, caller: TrainerDep, session: ReadSession):
    """Label distribution and per-annotator figures (for the dashboard)."""
    return repo.run_stats(session, repo.get_run(session, caller, run_id))


@router.get("/{run_id}/pace", response_model=schemas.RunPace, responses=RUN_ERRORS)
def run_pace(
    run_id: Id,
    caller: TrainerDep,
    session: ReadSession,
    window_s: Annotated[int, Query(ge=60, le=86_400, description="The recent rates' window, in seconds.")] = 600,
):
    """Ask and answer rates and the age of answered queries (for the dashboard)."""
    return repo.run_pace(session, repo.get_run(session, caller, run_id), window_s, utcnow())


@router.get(
    "/{run_id}/export",
    response_class=StreamingResponse,
    responses={200: {"content": {"application/x-ndjson": {}}}, **RUN_ERRORS},
)
def export_run(run_id: Id, caller: AdminDep, session: ReadSession, request: Request):
    """Every query of the run, one JSON object a line, with its segments, selection and labels;
    first the run's line, with every version of its instructions (`instructions_history`)."""
    run = repo.get_run(session, caller, run_id)  # a 403/404 before the response starts

    def lines():
        # The request's session is closed once the response starts: stream from a session of our own,
        # one snapshot of the database (PostgreSQL: REPEATABLE READ; SQLite's read is one already),
        # so that the run line's counts, the queries' status and their labels agree.
        with request.app.state.db.session(write=False) as export_session:
            if export_session.get_bind().dialect.name == "postgresql":
                export_session.connection(execution_options={"isolation_level": "REPEATABLE READ"})
            snapshot = export_session.get(type(run), run.id)
            run_row = repo.run_public(export_session, [snapshot])[0]
            history = instructions_history(export_session, snapshot).model_dump(mode="json")["versions"]
            yield json.dumps({"type": "run", **run_row.model_dump(mode="json"), "instructions_history": history}) + "\n"
            for chunk in repo.iter_run_queries(export_session, snapshot):
                labels = repo.labels_of_queries(export_session, [q.id for q in chunk])
                block = []
                for query in chunk:
                    record = {
                        "type": "query",
                        "id": query.id,
                        "batch_id": query.batch_id,
                        "status": query.status,
                        "segments": [views.segment_public(s, caller).model_dump() for s in query.segments],
                        "videos": {"first": query.video_first, "second": query.video_second},
                        "video": query.video,
                        "reference_step_reward": query.reference_step_reward,
                        "selection": query.selection,
                        "labels": [views.label_public(x).model_dump(mode="json") for x in labels[query.id]],
                    }
                    block.append(json.dumps(record) + "\n")
                yield "".join(block)  # a chunk of queries at a time: one hand-off per chunk, not per line

    filename = f"run-{run.id}.jsonl"
    return StreamingResponse(
        lines(),
        media_type="application/x-ndjson",
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )


@router.put(
    "/{run_id}/evaluations/{step}/video",
    response_model=schemas.EvaluationPublic,
    responses=schemas.VIDEO_UPLOAD_ERRORS,
    openapi_extra=schemas.VIDEO_UPLOAD_BODY,
)
async def put_evaluation_video(
    run_id: Id,
    step: Annotated[int, Path(ge=0, le=schemas.DB_INT_MAX, description="The env step of the evaluation.")],
    request: Request,
    caller: TrainerDep,
    media: MediaDep,
    settings: SettingsDep,
    queries: Annotated[int, Query(ge=0, le=schemas.DB_INT_MAX, description="Queries asked by then.")],
    labels: Annotated[int, Query(ge=0, le=schemas.DB_INT_MAX, description="Labels trained on by then.")],
):
    """A video of the policy at an evaluation (one deterministic episode); again at the same
    step replaces it."""
    data, content_type = await read_video(request, settings.max_video_bytes)
    return await run_in_threadpool(
        _store_evaluation, request, caller, run_id, step, queries, labels, data, content_type, media, settings
    )


def _store_evaluation(
    request: Request,
    caller,
    run_id: int,
    step: int,
    queries: int,
    labels: int,
    data: bytes,
    content_type: str,
    media,
    settings,
) -> schemas.EvaluationPublic:
    db = request.app.state.db
    with db.session(write=False) as session:  # refuse before writing a file that would not be used
        run = repo.get_run(session, caller, run_id)
        if run.status != "running":
            raise repo.Conflict(f"run {run_id} is {run.status}: it takes no more evaluations")
    sha256 = hashlib.sha256(data).hexdigest()
    media.save(data, content_type)
    with db.session(write=True) as session:
        # again, under the run's row lock (FOR SHARE): a run marked finished meanwhile takes no
        # evaluation, and one being marked finished waits for this one to commit
        run = repo.get_run(session, caller, run_id, lock="share")
        if run.status != "running":
            raise repo.Conflict(f"run {run_id} is {run.status}: it takes no more evaluations")
        repo.store_video_row(session, sha256, content_type, len(data))
        evaluation = repo.put_evaluation(session, run, step, queries, labels, sha256)
        media.save(data, content_type)  # as for a query's video: written again if a prune took it meanwhile
        answer = views.evaluation_public(evaluation, media, settings.media_url_ttl_s)
        session.commit()
        return answer


@router.get("/{run_id}/evaluations", response_model=list[schemas.EvaluationPublic], responses=RUN_ERRORS)
def list_evaluations(run_id: Id, caller: AnyRoleDep, session: ReadSession, media: MediaDep, settings: SettingsDep):
    """The policy's videos, latest first (for the dashboard, and the labelling page on request)."""
    run = repo.get_run(session, caller, run_id)
    return [views.evaluation_public(e, media, settings.media_url_ttl_s) for e in repo.list_evaluations(session, run)]
