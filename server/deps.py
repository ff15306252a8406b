"""Request dependencies: the database session, the caller, and role checks."""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request
from fastapi.concurrency import run_in_threadpool
from sqlalchemy.orm import Session

from . import sessions
from .auth import Principal, hash_token, lookup, lookup_session
from .media import MediaStore
from .schemas import DB_INT_MAX
from .settings import Settings

# The dependencies below are `async def` so that FastAPI runs them on the event loop rather
# than sending each to the thread pool: they do no blocking work (a session connects lazily,
# inside the endpoint, which does run in the pool). Closing returns the connection to the pool.


async def _read_session(request: Request) -> AsyncIterator[Session]:
    with request.app.state.db.session(write=False) as session:
        yield session


async def _write_session(request: Request) -> AsyncIterator[Session]:
    with request.app.state.db.session(write=True) as session:
        yield session


ReadSession = Annotated[Session, Depends(_read_session)]
WriteSession = Annotated[Session, Depends(_write_session)]


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_media(request: Request) -> MediaStore:
    return request.app.state.media


SettingsDep = Annotated[Settings, Depends(get_settings)]
# A row id in a path: out of range for the id column is a 422, not a database error.
Id = Annotated[int, Path(ge=1, le=DB_INT_MAX)]
MediaDep = Annotated[MediaStore, Depends(get_media)]


def bearer_token(request: Request) -> str | None:
    header = request.headers.get("authorization")
    if header:
        scheme, _, token = header.partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise HTTPException(401, "Authorization header must be 'Bearer <token>'", {"WWW-Authenticate": "Bearer"})
        return token.strip()
    return None


async def current_principal(request: Request) -> Principal:
    token = bearer_token(request)
    if token is not None:
        return await _cached_principal(request, hash_token(token), lookup, token)
    cookie = request.cookies.get(sessions.COOKIE)
    if cookie is None:
        raise HTTPException(401, "missing token: send 'Authorization: Bearer <token>'", {"WWW-Authenticate": "Bearer"})
    # The cookie is SameSite=Strict, so other sites' pages cannot send it; a sibling subdomain
    # (same site) still could. Browsers say where a request comes from: the cookie is honoured
    # only from this origin's own pages (or a typed address). Clients without the header pass.
    fetch_site = request.headers.get("sec-fetch-site")
    if fetch_site is not None and fetch_site not in ("same-origin", "none"):
        raise HTTPException(403, f"a session cookie is accepted only from this service's own pages, not {fetch_site!r}")
    signed = sessions.read_cookie(request.app.state.media.secret, cookie)
    if signed is None:
        raise HTTPException(401, "the session has expired or is invalid: log in again", {"WWW-Authenticate": "Bearer"})
    return await _cached_principal(
        request,
        f"session:{cookie}",
        lookup_session,
        signed,
        "the session has ended (logged out or revoked): log in again",
    )


async def _cached_principal(
    request: Request, key: str, find, value, refused: str = "unknown or revoked token"
) -> Principal:
    """The caller from the token cache, or from the database (`find(session, value)`) on a miss."""
    cache = request.app.state.token_cache
    principal = cache.get(key)
    if principal is None:
        principal = await run_in_threadpool(_find, request, find, value)
        if principal is None:
            raise HTTPException(401, refused, {"WWW-Authenticate": "Bearer"})
        cache.put(key, principal)
    return principal


def _find(request: Request, find, value) -> Principal | None:
    with request.app.state.db.connection(write=False) as connection:
        return find(connection, value)


def require(*roles: str):
    """A dependency that admits the given roles, and admins always."""
    allowed = set(roles) | {"admin"}

    async def check(request: Request) -> Principal:
        # current_principal called here rather than as a sub-dependency: one level fewer for
        # FastAPI to resolve on every request
        principal = await current_principal(request)
        if principal.role not in allowed:
            raise HTTPException(
                403, f"role {principal.role!r} may not do this; needs one of: {', '.join(sorted(allowed))}"
            )
        return principal

    return check


AdminDep = Annotated[Principal, Depends(require("admin"))]
TrainerDep = Annotated[Principal, Depends(require("trainer"))]
labeler = require("labeler", "teacher")  # (also the hot path's check, hotpath.py)
LabelerDep = Annotated[Principal, Depends(labeler)]
AnyRoleDep = Annotated[Principal, Depends(current_principal)]
