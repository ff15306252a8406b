"""Video files, stored under the media folder by the SHA-256 of their bytes, and signed URLs."""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import tempfile
import time
from pathlib import Path

CONTENT_TYPES = {"video/mp4": ".mp4", "video/webm": ".webm"}
SECRET_FILE = ".secret_key"


class MediaError(Exception):
    def __init__(self, status_code: int, detail: str) -> None:
        super().__init__(detail)
        self.status_code = status_code
        self.detail = detail


# ISO-BMFF brands of still images (HEIF/HEIC, AVIF, Canon raw): an `ftyp` box, but not a video.
IMAGE_BRANDS = {b"heic", b"heix", b"heim", b"heis", b"hevc", b"hevx", b"mif1", b"msf1", b"avif", b"avis", b"crx "}


def sniff_content_type(head: bytes) -> str | None:
    """What the first bytes say the file is: ISO-BMFF video (`ftyp` box, not an image brand) or
    Matroska/WebM (EBML)."""
    if len(head) >= 12 and head[4:8] == b"ftyp":
        return None if head[8:12] in IMAGE_BRANDS else "video/mp4"
    if head[:4] == b"\x1a\x45\xdf\xa3":
        return "video/webm"
    return None


def check_video(data: bytes, declared: str) -> None:
    if declared not in CONTENT_TYPES:
        raise MediaError(415, f"Content-Type must be one of {', '.join(CONTENT_TYPES)}; got {declared or 'none'!r}")
    sniffed = sniff_content_type(data[:64])
    if sniffed is None:
        raise MediaError(415, f"the body is not an MP4 or WebM video (declared {declared})")
    if sniffed != declared:
        raise MediaError(415, f"the body is {sniffed} but Content-Type says {declared}")


class MediaStore:
    def __init__(self, root: Path, secret_key: str | None = None) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.secret = (secret_key or self._load_or_make_secret()).encode()

    def _load_or_make_secret(self) -> str:
        # Shared by every worker that serves this media folder; made once, atomically.
        path = self.root / SECRET_FILE
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            for _ in range(50):
                value = path.read_text().strip()
                if value:
                    return value
                time.sleep(0.01)
            raise RuntimeError(f"{path} is empty") from None
        value = secrets.token_hex(32)
        with os.fdopen(fd, "w") as handle:
            handle.write(value)
        return value

    def path_for(self, sha256: str, content_type: str) -> Path:
        return self.root / sha256[:2] / f"{sha256}{CONTENT_TYPES[content_type]}"

    def save(self, data: bytes, content_type: str) -> str:
        """Store the bytes (once per content) and return their SHA-256."""
        sha256 = hashlib.sha256(data).hexdigest()
        final = self.path_for(sha256, content_type)
        if final.exists() and final.stat().st_size == len(data):
            return sha256
        try:
            final.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=final.parent, prefix=".upload-")
            try:
                with os.fdopen(fd, "wb") as handle:
                    handle.write(data)
                    handle.flush()
                    os.fsync(handle.fileno())
                os.replace(tmp, final)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
        except OSError as exc:
            raise MediaError(507, f"could not store the video: {exc.strerror or exc}") from exc
        return sha256

    # Signed URLs let a plain <video> element (which sends no Authorization header) load a file.

    def sign(self, sha256: str, expires: int) -> str:
        return hmac.new(self.secret, f"{sha256}:{expires}".encode(), hashlib.sha256).hexdigest()[:32]

    def signed_url(self, sha256: str, ttl_s: int) -> str:
        # Round the expiry so repeated calls give the same URL and the browser can cache it.
        expires = (int(time.time()) // 600 + 1) * 600 + ttl_s
        return f"/media/{sha256}?exp={expires}&sig={self.sign(sha256, expires)}"

    def verify(self, sha256: str, expires: int, signature: str) -> bool:
        # compared as bytes: compare_digest refuses a str with characters beyond ASCII
        return expires >= time.time() and hmac.compare_digest(self.sign(sha256, expires).encode(), signature.encode())


async def read_video(request, limit: int) -> tuple[bytes, str]:
    """An uploaded video's bytes and content type, read as a stream up to `limit` bytes (413
    beyond it), refused when empty or not an MP4 or WebM."""
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise MediaError(413, f"video of {int(declared)} bytes exceeds the limit of {limit} bytes")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise MediaError(413, f"video exceeds the limit of {limit} bytes")
        chunks.append(chunk)
    data = b"".join(chunks)
    if not data:
        raise MediaError(422, "empty body: send the video's bytes")
    check_video(data, content_type)
    return data, content_type
