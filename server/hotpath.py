"""`next` and `label`, the two requests a labeller makes per answer, past FastAPI's per-request machinery.

A request to `GET /api/v1/queries/next` or `POST /api/v1/queries/{id}/labels` that is plainly
well-formed (the parameters the route takes and nothing else, each a valid id; a JSON body that
`LabelIn` accepts) from a caller the route admits is answered here, by the same functions the
routes use (`queries._lease`, `queries._label`) and the same exception handlers. Everything else
(a malformed request, an unknown token, a role the route refuses, any other path) goes on to the
FastAPI routes as before, untouched, so every error answer stays the routes' own. Skipped for
the two requests: the router's matching, dependency solving, parameter and body validation in
FastAPI's generic form, and its response handling (with uvicorn's part, the framework was about
half of the service's CPU per label in issue 18's profiles). The OpenAPI document still
describes the routes, whose contract this keeps.
"""

from __future__ import annotations

import re
from urllib.parse import parse_qsl

from fastapi import HTTPException
from pydantic import ValidationError
from starlette.requests import Request
from starlette.responses import Response
from starlette.routing import get_route_path
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from . import limits, schemas
from .deps import labeler
from .routes import queries

LABELS = re.compile(r"^/api/v1/queries/([1-9][0-9]{0,9})/labels$")
NEXT = "/api/v1/queries/next"
ID = re.compile(r"^[1-9][0-9]{0,9}$")
MAX_EXCLUDE = 20  # as the route's `exclude` (Query(max_length=20))


def _id(text: str) -> int | None:
    if ID.match(text):
        value = int(text)
        if value <= schemas.DB_INT_MAX:
            return value
    return None


def _next_params(query_string: bytes) -> tuple[int | None, list[int]] | None:
    """(run_id, exclude) when the query string is only those, well-formed; else None."""
    run_id, exclude = None, []
    for name, value in parse_qsl(query_string.decode("latin-1"), keep_blank_values=True):
        number = _id(value)
        if number is None:
            return None
        if name == "run_id" and run_id is None:
            run_id = number
        elif name == "exclude" and len(exclude) < MAX_EXCLUDE:
            exclude.append(number)
        else:  # a repeated run_id, too many excludes, a parameter the route does not take
            return None
    return run_id, exclude


class HotPath:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            method = scope["method"]
            if method == "GET" and get_route_path(scope) == NEXT:
                params = _next_params(scope["query_string"])
                if params is not None and await self._next(scope, receive, send, *params):
                    return
            elif method == "POST" and (match := LABELS.match(get_route_path(scope))):
                await self._label(scope, receive, send, int(match.group(1)))
                return
        await self.app(scope, receive, send)

    async def _caller(self, request: Request):
        try:
            return await labeler(request)
        except HTTPException:  # the route answers it (401, 403), as it would have
            return None

    async def _next(self, scope: Scope, receive: Receive, send: Send, run_id: int | None, exclude: list[int]) -> bool:
        request = Request(scope, receive)
        caller = await self._caller(request)
        if caller is None:
            return False
        state = request.app.state
        try:
            body = await state.db.run_write(queries._lease, state, caller, run_id, exclude)
        except Exception as exc:
            await _handled(request, exc, scope, receive, send)
            return True
        response = Response(status_code=204) if body is None else Response(body, media_type="application/json")
        await response(scope, receive, send)
        return True

    async def _label(self, scope: Scope, receive: Receive, send: Send, query_id: int) -> None:
        messages, body = await _read_body(receive)
        replay = limits.replay(messages, receive)
        data = None
        if messages and messages[-1]["type"] == "http.request" and _is_json(scope):
            try:
                data = schemas.LabelIn.model_validate_json(body)
            except ValidationError:
                pass
        request = Request(scope, replay)
        caller = None if data is None or query_id > schemas.DB_INT_MAX else await self._caller(request)
        if caller is None:
            await self.app(scope, replay, send)
            return
        db = request.app.state.db
        try:
            answer = await db.run_write(queries._label, db, caller, query_id, data)
        except Exception as exc:
            await _handled(request, exc, scope, replay, send)
            return
        await Response(answer, status_code=201, media_type="application/json")(scope, replay, send)


def _is_json(scope: Scope) -> bool:
    for name, value in scope["headers"]:
        if name == b"content-type":
            return value.split(b";", 1)[0].strip().lower() == b"application/json"
    return False


async def _read_body(receive: Receive) -> tuple[list[Message], bytes]:
    """The request's messages (handed on as they came if the route answers) and its body."""
    messages, chunks = [], []
    while True:
        message = await receive()
        messages.append(message)
        if message["type"] != "http.request":  # the client went away
            return messages, b""
        chunks.append(message.get("body", b""))
        if not message.get("more_body", False):
            return messages, b"".join(chunks)


async def _handled(request: Request, exc: Exception, scope: Scope, receive: Receive, send: Send) -> None:
    """An error from the work, answered by the app's handler for it, as the route's would be."""
    handlers = request.app.exception_handlers
    for cls in type(exc).__mro__:
        handler = handlers.get(cls)
        if handler is not None:
            response = await handler(request, exc)
            await response(scope, receive, send)
            return
    raise exc
