"""The application factory: `create_app(settings)` builds one service over one database."""

from __future__ import annotations

import logging
import math
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated

from fastapi import FastAPI, HTTPException, Query, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from sqlalchemy import text
from sqlalchemy.exc import DBAPIError, IntegrityError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.exceptions import HTTPException as StarletteHTTPException

from .auth import TokenCache
from .db import Database
from .hotpath import HotPath
from .limits import BodyLimit
from .media import MediaError, MediaStore
from .models import Video
from .repository import ServiceError
from .routes import admin, batches, queries, runs
from .schemas import error_responses
from .settings import Settings

log = logging.getLogger("rlhf.server")
VIDEO_TYPES = ("video/mp4", "video/webm")


def _json_safe(value):
    """NaN and infinity as strings: a 422 that echoes a NaN input must still be valid JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def _constraint(exc: IntegrityError) -> str:
    """The violated constraint's name (PostgreSQL), or the database's own words for it (SQLite)."""
    name = getattr(getattr(exc.orig, "diag", None), "constraint_name", None)
    if name:
        return name
    return str(exc.orig).strip().splitlines()[0] if exc.orig is not None else "a constraint"


def create_app(settings: Settings | None = None, *, database: Database | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        yield
        app.state.db.dispose()

    app = FastAPI(
        title="RLHF labeling service",
        version="0.1.0",
        summary="Pairs of trajectory segments in, preference labels out.",
        lifespan=lifespan,
        telemetry={"tracing": settings.telemetry, "metrics": settings.telemetry, "logs": settings.telemetry},
    )
    app.state.settings = settings
    app.state.db = database or Database.from_settings(settings)
    app.state.media = MediaStore(settings.media_dir, settings.secret_key)
    app.state.token_cache = TokenCache(settings.auth_cache_s)
    app.add_middleware(HotPath)  # (the last added runs first: BodyLimit, then HotPath)
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)

    @app.exception_handler(ServiceError)
    async def service_error(_request: Request, exc: ServiceError) -> JSONResponse:
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code)

    @app.exception_handler(MediaError)
    async def media_error(_request: Request, exc: MediaError) -> JSONResponse:
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
        # FastAPI answers a JSON body it cannot decode to text (not UTF-8) with a bare 400; it is as
        # malformed as broken JSON, which is a 422, so answer it the same way.
        if exc.status_code == 400 and isinstance(exc.__cause__, UnicodeDecodeError | RecursionError):
            issue = {
                "type": "json_invalid",
                "loc": ["body"],
                "msg": "JSON decode error",
                "input": {},
                "ctx": {
                    "error": "the body is not UTF-8 JSON"
                    if isinstance(exc.__cause__, UnicodeDecodeError)
                    else "the body is nested too deeply"
                },
            }
            return JSONResponse({"detail": [issue]}, status_code=422)
        return await http_exception_handler(request, exc)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse({"detail": _json_safe(jsonable_encoder(exc.errors()))}, status_code=422)

    @app.exception_handler(PoolTimeoutError)
    async def database_busy(_request: Request, exc: PoolTimeoutError) -> JSONResponse:
        log.warning("no database connection free in time: %s", exc)
        return JSONResponse(
            {"detail": "the service is overloaded; try again shortly"}, status_code=503, headers={"Retry-After": "1"}
        )

    @app.exception_handler(IntegrityError)
    async def integrity_conflict(request: Request, exc: IntegrityError) -> JSONResponse:
        # The last line of defence: every write path checks its constraints under the locks it
        # takes (repository.py), so a violation that gets here is a race those checks missed.
        # The database refused the write and the transaction was rolled back: nothing was
        # stored, and the client learns so, rather than a 500 that it may retry forever.
        constraint = _constraint(exc)
        log.warning(
            "integrity error on %s %s (%s): %s",
            request.method,
            request.url.path,
            constraint,
            str(exc.orig).strip().splitlines()[0] if exc.orig is not None else exc,
        )
        return JSONResponse(
            {
                "detail": f"the request conflicts with what is stored ({constraint}): nothing was "
                "changed; read the current state before trying again"
            },
            status_code=409,
        )

    @app.exception_handler(OperationalError)
    async def database_unavailable(_request: Request, exc: OperationalError) -> JSONResponse:
        log.warning("database unavailable: %s", exc.orig)
        return JSONResponse(
            {"detail": "the database is unavailable; try again shortly"}, status_code=503, headers={"Retry-After": "1"}
        )

    @app.get("/healthz", tags=["health"], responses=error_responses(503))
    def healthz(request: Request) -> dict[str, str]:
        try:
            with request.app.state.db.session(write=False) as session:
                session.execute(text("SELECT 1"))
        except DBAPIError as exc:
            raise HTTPException(503, "the database does not answer") from exc
        return {"status": "ok"}

    @app.get(
        "/media/{sha256}",
        tags=["media"],
        response_class=FileResponse,
        responses={
            200: {"content": {t: {"schema": {"type": "string", "format": "binary"}} for t in VIDEO_TYPES}},
            206: {
                "description": "The part of the video a Range header asked for.",
                "content": {t: {"schema": {"type": "string", "format": "binary"}} for t in VIDEO_TYPES},
            },
            400: {"description": "A malformed Range header (an end before its start, a unit other than bytes)."},
            416: {"description": "The Range header asks for bytes the video does not have."},
            **error_responses(403, 404, 410, 422, 503),
        },
    )
    def media_file(
        sha256: str,
        request: Request,
        exp: Annotated[int, Query()],
        sig: Annotated[str, Query(max_length=64)],
    ):
        """A stored video, by signed URL (as given in a query's `videos`); supports HTTP Range."""
        store: MediaStore = request.app.state.media
        if len(sha256) != 64 or not all(c in "0123456789abcdef" for c in sha256):
            raise HTTPException(404, "no such video")
        if not store.verify(sha256, exp, sig):
            raise HTTPException(403, "the video link is invalid or has expired")
        for content_type in ("video/mp4", "video/webm"):
            path = store.path_for(sha256, content_type)
            if path.exists():
                return FileResponse(
                    path,
                    media_type=content_type,
                    headers={"Cache-Control": "private, max-age=3600", "X-Content-Type-Options": "nosniff"},
                )
        with request.app.state.db.session(write=False) as session:
            video = session.get(Video, sha256)
        if video is not None and video.pruned_at is not None:
            raise HTTPException(410, "the video was pruned (rlhf media prune) after its query was final")
        raise HTTPException(404, "no such video")

    for module in (runs, batches, queries, admin):
        app.include_router(module.router)
    _mount_webui(app)
    return app


def _mount_webui(app: FastAPI) -> None:
    """The labelling page at /, the dashboard at /admin, their assets under /ui (webui/)."""
    import webui

    root = Path(webui.__file__).parent
    app.mount("/ui", StaticFiles(directory=root / "static"), name="ui")

    @app.get("/", include_in_schema=False)
    def label_page() -> FileResponse:
        return FileResponse(root / "label.html", headers={"Cache-Control": "no-cache"})

    @app.get("/admin", include_in_schema=False)
    def admin_page() -> FileResponse:
        return FileResponse(root / "admin.html", headers={"Cache-Control": "no-cache"})


def create_app_from_env() -> FastAPI:
    """For `uvicorn --factory` and worker processes: settings from RLHF_* variables."""
    return create_app(Settings())
