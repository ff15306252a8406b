"""Bearer tokens: made once, stored as SHA-256 hashes, checked on every `/api/v1` call."""

from __future__ import annotations

import hashlib
import secrets
import threading
import time
from dataclasses import dataclass

from sqlalchemy import Connection, select
from sqlalchemy.orm import Session

from .models import Annotator

TOKEN_PREFIX = "rlhf_"


@dataclass(frozen=True)
class Principal:
    """The caller of a request."""

    id: int
    name: str
    role: str

    @property
    def label_source(self) -> str:
        return "scripted" if self.role == "teacher" else "human"


def new_token() -> str:
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def lookup(session: Session | Connection, token: str) -> Principal | None:
    row = session.execute(
        select(Annotator.id, Annotator.name, Annotator.role).where(
            Annotator.token_hash == hash_token(token), Annotator.revoked_at.is_(None)
        )
    ).first()
    return None if row is None else Principal(row.id, row.name, row.role)


def lookup_session(session: Session | Connection, cookie: tuple[int, int]) -> Principal | None:
    """The caller of a session cookie `(annotator id, epoch)`: not revoked, and not logged out since."""
    annotator_id, epoch = cookie
    row = session.execute(
        select(Annotator.id, Annotator.name, Annotator.role).where(
            Annotator.id == annotator_id, Annotator.session_epoch == epoch, Annotator.revoked_at.is_(None)
        )
    ).first()
    return None if row is None else Principal(row.id, row.name, row.role)


class TokenCache:
    """Remembers successful lookups for `ttl_s` so a busy labeler costs no query per request.

    Only hits are cached, so a new token works at once; a revoked one stops within `ttl_s`
    in every worker, and at once in the worker that revoked it.
    """

    def __init__(self, ttl_s: float) -> None:
        self.ttl_s = ttl_s
        self._entries: dict[str, tuple[Principal, float]] = {}
        self._lock = threading.Lock()

    def get(self, token_hash: str) -> Principal | None:
        if self.ttl_s <= 0:
            return None
        with self._lock:
            entry = self._entries.get(token_hash)
        if entry is None or entry[1] < time.monotonic():
            return None
        return entry[0]

    def put(self, token_hash: str, principal: Principal) -> None:
        if self.ttl_s <= 0:
            return
        with self._lock:
            if len(self._entries) > 10_000:
                self._entries.clear()
            self._entries[token_hash] = (principal, time.monotonic() + self.ttl_s)

    def forget_annotator(self, annotator_id: int) -> None:
        with self._lock:
            for key in [k for k, (p, _) in self._entries.items() if p.id == annotator_id]:
                del self._entries[key]
