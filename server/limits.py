"""A cap on request bodies other than video uploads, checked before anything parses them.

Field validators already bound each JSON field, but only after the whole body has been read and
parsed; without a cap a client could make a worker parse megabytes of nested JSON. Video uploads
(PUT .../videos/{side}) stream under their own, larger limit (`max_video_bytes`).

A body with a Content-Length over the limit is refused at once. A chunked body (with or without
a Content-Length beside it, which then means nothing: h11 frames such a body as chunked) is read
up to the limit and handed on from memory; a plain Content-Length body is already held to its
declared length by the HTTP parser.
"""

from __future__ import annotations

import json
import re

from starlette.routing import get_route_path
from starlette.types import ASGIApp, Message, Receive, Scope, Send

VIDEO_UPLOAD = re.compile(r"^/api/v1/(queries/[^/]+/videos/[^/]+|runs/[^/]+/evaluations/[^/]+/video)/?$")


class BodyLimit:
    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or VIDEO_UPLOAD.match(get_route_path(scope)):
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        declared = headers.get(b"content-length")
        if b"chunked" not in headers.get(b"transfer-encoding", b"").lower():
            if declared is not None and declared.isdigit() and int(declared) > self.limit:
                await self._refuse(
                    send, f"request body of {int(declared)} bytes exceeds the limit of {self.limit} bytes"
                )
                return
            await self.app(scope, receive, send)
            return
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                await self.app(scope, replay([message], receive), send)
                return
            chunks.append(message.get("body", b""))
            size += len(chunks[-1])
            if size > self.limit:
                await self._refuse(send, f"request body exceeds the limit of {self.limit} bytes")
                return
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        await self.app(scope, replay([{"type": "http.request", "body": body, "more_body": False}], receive), send)

    @staticmethod
    async def _refuse(send: Send, detail: str) -> None:
        body = json.dumps({"detail": detail}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


def replay(messages: list[Message], receive: Receive) -> Receive:
    """A `receive` that gives `messages` first, then what `receive` gives."""
    pending = list(messages)

    async def receive_next() -> Message:
        if pending:
            return pending.pop(0)
        return await receive()

    return receive_next
