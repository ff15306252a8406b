"""Annotators and their tokens; who am I."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request, Response, status
from fastapi.responses import JSONResponse
from sqlalchemy.exc import OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError

from .. import repository as repo
from .. import schemas, sessions
from ..auth import lookup
from ..deps import AdminDep, AnyRoleDep, Id, ReadSession, WriteSession
from ..schemas import error_responses

router = APIRouter(prefix="/api/v1", tags=["annotators"])


@router.get("/me", response_model=schemas.Whoami, responses=error_responses(401, 503))
def whoami(caller: AnyRoleDep, session: ReadSession):
    from ..models import Annotator

    return schemas.Whoami.model_validate(session.get(Annotator, caller.id))


@router.post("/session", response_model=schemas.Whoami, responses=error_responses(401, 422, 503))
def log_in(data: schemas.SessionCreate, request: Request, response: Response, session: ReadSession):
    """Log in with a token: the answer sets a session cookie (HttpOnly, SameSite=Strict) for the web UI."""
    from ..models import Annotator

    principal = lookup(session, data.token)
    if principal is None:
        raise HTTPException(401, "that token is not valid, or it was revoked", {"WWW-Authenticate": "Bearer"})
    settings = request.app.state.settings
    annotator = session.get(Annotator, principal.id)
    cookie = sessions.make_cookie(
        request.app.state.media.secret, principal.id, annotator.session_epoch, settings.session_s
    )
    response.set_cookie(
        sessions.COOKIE,
        cookie,
        max_age=settings.session_s,
        httponly=True,
        samesite="strict",
        path="/",
        secure=request.url.scheme == "https",
    )
    return schemas.Whoami.model_validate(annotator)


@router.delete("/session", status_code=status.HTTP_204_NO_CONTENT, responses=error_responses(503))
def log_out(request: Request, session: WriteSession) -> Response:
    """End the session: the cookie is deleted, and it and every other cookie of the same annotator
    (another browser's, or a copy) stop working. Bearer tokens are not affected."""
    value = request.cookies.get(sessions.COOKIE)
    signed = None if value is None else sessions.read_cookie(request.app.state.media.secret, value)
    response = Response(status_code=status.HTTP_204_NO_CONTENT)
    if signed is not None:
        try:
            if repo.end_sessions(session, *signed):
                session.commit()
                request.app.state.token_cache.forget_annotator(signed[0])
        except (OperationalError, PoolTimeoutError):  # this browser is logged out all the same
            response = JSONResponse(
                {
                    "detail": "logged out in this browser, but the database is unavailable, so "
                    "the session still works in other browsers: log in and out again later to end it there"
                },
                status_code=503,
                headers={"Retry-After": "1"},
            )
    response.delete_cookie(sessions.COOKIE, path="/")
    return response


@router.post(
    "/annotators",
    status_code=status.HTTP_201_CREATED,
    response_model=schemas.AnnotatorCreated,
    responses=error_responses(401, 403, 422, 503),
)
def create_annotator(data: schemas.AnnotatorCreate, caller: AdminDep, session: WriteSession):
    """Make an annotator and its token. The token is in this answer only."""
    annotator, token = repo.create_annotator(session, data.name, data.role)
    session.commit()
    return schemas.AnnotatorCreated(**schemas.AnnotatorPublic.model_validate(annotator).model_dump(), token=token)


@router.get("/annotators", response_model=list[schemas.AnnotatorPublic], responses=error_responses(401, 403, 503))
def list_annotators(caller: AdminDep, session: ReadSession):
    return [schemas.AnnotatorPublic.model_validate(a) for a in repo.list_annotators(session)]


@router.post(
    "/annotators/{annotator_id}/revoke",
    response_model=schemas.AnnotatorPublic,
    responses=error_responses(401, 403, 404, 409, 422, 503),
)
def revoke_annotator(annotator_id: Id, caller: AdminDep, session: WriteSession, request: Request):
    annotator = repo.revoke_annotator(session, annotator_id, caller)
    session.commit()
    request.app.state.token_cache.forget_annotator(annotator_id)
    return schemas.AnnotatorPublic.model_validate(annotator)
