"""Leasing queries, labelling them, and the trainer's video uploads."""

from __future__ import annotations

import hashlib
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool

from .. import repository as repo
from .. import schemas, views
from ..auth import Principal
from ..deps import Id, LabelerDep, MediaDep, ReadSession, SettingsDep, TrainerDep
from ..media import read_video
from ..models import utcnow
from ..schemas import error_responses

router = APIRouter(prefix="/api/v1/queries", tags=["queries"])


@router.get(
    "/next",
    response_model=schemas.AssignedQuery,
    responses={
        204: {"description": "No query is ready for this annotator."},
        **error_responses(401, 403, 404, 422, 503),
    },
)
async def next_query(
    request: Request,
    caller: LabelerDep,
    run_id: Annotated[int | None, Query(ge=1, le=schemas.DB_INT_MAX, description="Only queries of this run.")] = None,
    exclude: Annotated[list[schemas.DbId], Query(max_length=20, description="Query ids not to hand back now.")] = [],  # noqa: B006
):
    """Lease the next query to the caller, in the order they are shown it."""
    # One hand-off to a thread for the whole request, and the answer serialised once
    # (returned as a Response, so FastAPI does not validate it again against response_model).
    body = await request.app.state.db.run_write(_lease, request.app.state, caller, run_id, exclude)
    if body is None:
        return Response(status_code=status.HTTP_204_NO_CONTENT)
    return Response(body, media_type="application/json")


def _lease(state, caller: Principal, run_id: int | None, exclude: list[int]) -> bytes | None:
    settings = state.settings
    # (`next` is one statement on PostgreSQL: repo.next_query)
    with state.db.connection(write=True, single=True) as connection:
        lease = repo.next_query(
            connection, caller, run_id, settings.lease_s, exclude, with_truth=caller.role in views.SEES_TRUE_REWARDS
        )
        if lease is None:
            return None
        body = views.assigned_public(lease, caller, state.media, settings.media_url_ttl_s).model_dump_json()
        connection.commit()
    return body.encode()


@router.get("/waiting", response_model=schemas.Waiting, responses=error_responses(401, 403, 422, 503))
def waiting(
    caller: LabelerDep,
    session: ReadSession,
    run_id: Annotated[int | None, Query(ge=1, le=schemas.DB_INT_MAX, description="Only queries of this run.")] = None,
):
    """How many queries the caller could be given now (for the labelling page's progress)."""
    total, runs = repo.waiting_count(session, caller, run_id)
    return schemas.Waiting(
        ready=total,
        runs=[schemas.RunWaiting(run_id=run.id, name=run.name, env=run.env, ready=ready) for run, ready in runs],
    )


@router.post(
    "/{query_id}/labels",
    status_code=status.HTTP_201_CREATED,
    response_model=schemas.LabelPublic,
    responses=error_responses(401, 403, 404, 409, 422, 503),
)
async def post_label(query_id: Id, data: schemas.LabelIn, caller: LabelerDep, request: Request):
    """`choice` refers to the sides as `next` showed them; the stored `outcome` to the posted segments."""
    body = await request.app.state.db.run_write(_label, request.app.state.db, caller, query_id, data)
    return Response(body, status_code=status.HTTP_201_CREATED, media_type="application/json")


def _label(db, caller: Principal, query_id: int, data: schemas.LabelIn) -> bytes:
    with db.connection(write=True) as connection:
        label = repo.submit_label(connection, caller, query_id, data)
        connection.commit()  # the answer is acknowledged only once it is durable
    return views.label_public(label, caller.name).model_dump_json().encode()


@router.put(
    "/{query_id}/videos/{side}",
    response_model=schemas.QueryPublic,
    responses=schemas.VIDEO_UPLOAD_ERRORS,
    openapi_extra=schemas.VIDEO_UPLOAD_BODY,
)
async def put_video(
    query_id: Id,
    side: Literal["left", "right"],
    request: Request,
    caller: TrainerDep,
    media: MediaDep,
    settings: SettingsDep,
):
    """Upload one side's video (left: the first segment). The query is `ready` once both are there."""
    data, content_type = await read_video(request, settings.max_video_bytes)
    return await run_in_threadpool(_store_video, request, caller, query_id, side, data, content_type, media, settings)


def _store_video(
    request: Request, caller: Principal, query_id: int, side: str, data: bytes, content_type: str, media, settings
) -> schemas.QueryPublic:
    sha256 = hashlib.sha256(data).hexdigest()
    db = request.app.state.db
    with db.session(write=False) as session:  # refuse before writing a file that would not be used
        repo.check_video_change(repo.get_query(session, caller, query_id), side, sha256)
    media.save(data, content_type)
    with db.session(write=True) as session:
        query = repo.get_query(session, caller, query_id, lock=True)
        repo.attach_video(session, query, side, sha256, content_type, len(data))
        # The video's row is now held until commit (see repository.prune_videos); a prune that
        # committed since the file was written deleted it: write it again (else this is one stat).
        media.save(data, content_type)
        answer = views.query_public(query, caller, media, settings.media_url_ttl_s, utcnow())
        session.commit()
        return answer
