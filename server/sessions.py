"""Browser sessions: log in once with a token, then a signed cookie stands in for it.

The cookie holds `annotator_id.epoch.expires.signature` (HMAC-SHA256 with the service's secret,
the same one that signs video URLs), is HttpOnly and SameSite=Strict, and is checked on every
request like a token: a revoked annotator's session stops working as their token does. The
epoch is the annotator's `session_epoch` when the cookie was made; logging out increments it,
so that every cookie issued before (a copy included, in every browser) stops working.
Cross-site requests carry no SameSite=Strict cookie, and the API takes JSON bodies only, which
a cross-site form cannot send.
"""

from __future__ import annotations

import hashlib
import hmac
import time

COOKIE = "rlhf_session"


def _signature(secret: bytes, annotator_id: int, epoch: int, expires: int) -> str:
    message = f"session:{annotator_id}:{epoch}:{expires}".encode()
    return hmac.new(secret, message, hashlib.sha256).hexdigest()[:40]


def make_cookie(secret: bytes, annotator_id: int, epoch: int, ttl_s: int) -> str:
    expires = int(time.time()) + ttl_s
    return f"{annotator_id}.{epoch}.{expires}.{_signature(secret, annotator_id, epoch, expires)}"


def read_cookie(secret: bytes, value: str) -> tuple[int, int] | None:
    """(annotator id, session epoch) of a well-signed, unexpired cookie; None otherwise.

    Whether the epoch is still the annotator's is for the database to say (`auth.lookup_session`).
    """
    parts = value.split(".")
    # '²'.isdigit() is True; int() of more than 4,300 digits raises
    if len(parts) != 4 or not all(p.isascii() and p.isdigit() and len(p) <= 20 for p in parts[:3]):
        return None
    annotator_id, epoch, expires = (int(p) for p in parts[:3])
    signature = _signature(secret, annotator_id, epoch, expires)
    if expires < time.time() or not hmac.compare_digest(parts[3].encode(), signature.encode()):
        return None
    return annotator_id, epoch
