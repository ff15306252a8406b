"""Bad input on every endpoint: a 4xx with a specific `detail`, and nothing changes.

Each case builds what it needs (runs, batches, leases, ...), takes a snapshot of the state
(every table's row count, the status columns a request could flip, the media folder), sends one
bad request, and checks the status code, the `detail` text and that the snapshot is the same
afterwards. Like the rest of the service suite, every case runs on SQLite and on PostgreSQL.

Because a rejected request changes nothing, the cases of one database share one service and
one database (the module-scoped `world` below, built like conftest's `api`), which keeps ~200
cases per database fast; each case's snapshot check is what proves the sharing sound.
"""

from __future__ import annotations

import asyncio
import json
import re
import time
from collections.abc import Callable, Iterator
from functools import cached_property
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from server.app import create_app
from server.db import Database, make_engine
from server.models import Annotator, Batch, Query, Run
from server.settings import Settings
from tests.conftest import fresh_database_url
from tests.server.conftest import WEBM_HEAD, Api, auth, fake_mp4, make_token

LIMIT = 64 * 1024  # the test settings' max_video_bytes
MISSING = 999_999
INT32_MAX = 2**31 - 1  # PostgreSQL's INTEGER, the id and step columns
BIG = 2**63  # past SQLite's INTEGER too
TOO_BIG = f"Input should be less than or equal to {INT32_MAX}"
JSON_TYPE = {"Content-Type": "application/json"}


# --- the world a case needs, built on first use -----------------------------------------


class World:
    """Lazily made runs, queries and leases, so that each case pays only for what it uses."""

    def __init__(self, api: Api) -> None:
        self.api = api
        self.client = api.client

    def token(self, who: str) -> str:
        return getattr(self, who) if who.startswith("other") or who == "revoked" else getattr(self.api, who)

    def req(self, method: str, url: str, who: str | None = "trainer", *, headers: dict | None = None, **kwargs) -> dict:
        """The arguments of one request; `who` names the caller (None: no token at all)."""
        headers = dict(headers or {})
        if who is not None:
            headers.setdefault("Authorization", f"Bearer {self.token(who)}")
        return {"method": method, "url": url, "headers": headers, **kwargs}

    def raw(self, method: str, url: str, text: str, who: str | None = "trainer") -> dict:
        """A JSON body sent as text: how NaN, Infinity and broken JSON get through the client."""
        return self.req(method, url, who, content=text.encode(), headers=JSON_TYPE)

    def upload(
        self,
        query_id: Any,
        side: str = "left",
        data: Any = None,
        content_type: str | None = "video/mp4",
        who: str = "trainer",
    ) -> dict:
        headers = {"Content-Type": content_type} if content_type else {}
        data = fake_mp4(f"new-{query_id}-{side}") if data is None else data
        return self.req("PUT", f"/api/v1/queries/{query_id}/videos/{side}", who, content=data, headers=headers)

    # who

    @cached_property
    def other_trainer(self) -> str:
        return make_token(self.api.database, "trainer", "trainer-2")

    @cached_property
    def revoked_annotator(self) -> dict:
        made = self.client.post(
            "/api/v1/annotators", json={"name": "gone", "role": "labeler"}, headers=auth(self.api.admin)
        )
        assert made.status_code == 201, made.text
        revoked = self.client.post(f"/api/v1/annotators/{made.json()['id']}/revoke", headers=auth(self.api.admin))
        assert revoked.status_code == 200, revoked.text
        return made.json()

    @property
    def revoked(self) -> str:
        return self.revoked_annotator["token"]

    @cached_property
    def admin_id(self) -> int:
        return self.client.get("/api/v1/me", headers=auth(self.api.admin)).json()["id"]

    # runs

    @cached_property
    def run(self) -> int:
        return self.api.create_run()["id"]

    @cached_property
    def finished_run(self) -> int:
        run_id = self.api.create_run(name="finished")["id"]
        done = self.client.patch(f"/api/v1/runs/{run_id}", json={"status": "finished"}, headers=auth(self.api.trainer))
        assert done.status_code == 200, done.text
        return run_id

    @cached_property
    def other_run(self) -> int:
        made = self.client.post(
            "/api/v1/runs", json={"env": "cheetah_run", "method": "pebble"}, headers=auth(self.other_trainer)
        )
        assert made.status_code == 201, made.text
        return made.json()["id"]

    @cached_property
    def batch(self) -> int:
        return self.api.post_batch(self.run, 1)["id"]

    # queries, each in a run of its own so that `next` (filtered by run) picks exactly it

    def _ready(self) -> tuple[int, dict]:
        run_id = self.api.create_run()["id"]
        return run_id, self.api.ready_batch(run_id, 1)

    @cached_property
    def pending(self) -> int:
        return self.api.post_batch(self.run, 1)["queries"][0]["id"]

    @cached_property
    def other_query(self) -> int:
        body = {"queries": [{"segments": [{"start_step": 0, "length": 5}, {"start_step": 9, "length": 5}]}]}
        made = self.client.post(f"/api/v1/runs/{self.other_run}/batches", json=body, headers=auth(self.other_trainer))
        assert made.status_code == 201, made.text
        return made.json()["queries"][0]["id"]

    @cached_property
    def ready_batch(self) -> dict:
        return self._ready()[1]

    @cached_property
    def unassigned(self) -> int:
        """Ready, and nobody has asked for it."""
        return self.ready_batch["queries"][0]["id"]

    def _lease(self, who: str) -> tuple[int, int, int]:
        run_id, batch = self._ready()
        leased = self.api.next(self.token(who), run_id=run_id)
        assert leased.status_code == 200, leased.text
        return run_id, batch["id"], leased.json()["id"]

    @cached_property
    def leased(self) -> int:
        """Leased to the labeler: a good label would be taken."""
        return self._lease("labeler")[2]

    @cached_property
    def held_by_teacher(self) -> int:
        return self._lease("teacher")[2]

    @cached_property
    def expired(self) -> int:
        """Leased to the labeler, then its batch was closed."""
        _, batch_id, query_id = self._lease("labeler")
        closed = self.client.post(f"/api/v1/batches/{batch_id}/close", headers=auth(self.api.trainer))
        assert closed.status_code == 200 and closed.json()["queries"][0]["status"] == "expired", closed.text
        return query_id

    def _labeled(self, who: str) -> int:
        query_id = self._lease(who)[2]
        assert self.api.label(self.token(who), query_id, "left").status_code == 201
        return query_id

    @cached_property
    def labeled_by_teacher(self) -> int:
        return self._labeled("teacher")

    @cached_property
    def labeled_by_labeler(self) -> int:
        return self._labeled("labeler")

    # media

    @cached_property
    def video_url(self) -> str:
        return self.ready_batch["queries"][0]["videos"]["left"]

    @cached_property
    def video_sha(self) -> str:
        return self.video_url.split("?")[0].rsplit("/", 1)[1]

    @property
    def video_exp(self) -> int:
        return int(parse_qs(urlsplit(self.video_url).query)["exp"][0])

    @property
    def video_sig(self) -> str:
        return parse_qs(urlsplit(self.video_url).query)["sig"][0]

    def media_url(self, sha256: str, exp: int, sig: str | None = None) -> str:
        sig = self.client.app.state.media.sign(sha256, exp) if sig is None else sig
        return f"/media/{sha256}?exp={exp}&sig={sig}"


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def world(request, tmp_path_factory) -> Iterator[World]:
    """One service over one fresh database per database kind, as conftest's `api` builds it."""
    tmp = tmp_path_factory.mktemp(f"bad-input-{request.param}")
    url = fresh_database_url(request, request.param, tmp)
    database = Database(make_engine(url, pool_size=4))
    settings = Settings(database_url=url, media_dir=tmp / "media", max_video_bytes=LIMIT, auth_cache_s=0)
    try:
        with TestClient(create_app(settings, database=database)) as client:
            yield World(Api(client, database))
    finally:
        database.dispose()


# --- checking a rejection ----------------------------------------------------------------


def media_files(api: Api) -> set[Path]:
    root = api.client.app.state.media.root
    return {p.relative_to(root) for p in root.rglob("*") if p.is_file() and p.name != ".secret_key"}


def snapshot(api: Api) -> dict:
    """Row counts of every table, the status columns a request could flip, and the media files."""
    with api.database.session(write=False) as session:
        statuses = {
            "runs": sorted(tuple(row) for row in session.execute(select(Run.id, Run.status, Run.progress_step))),
            "batches": sorted(tuple(row) for row in session.execute(select(Batch.id, Batch.status))),
            "queries": sorted(
                tuple(row)
                for row in session.execute(
                    select(Query.id, Query.status, Query.n_labels, Query.n_skips, Query.video_first, Query.video_second)
                )
            ),
            "revoked": sorted(tuple(row) for row in session.execute(select(Annotator.id, Annotator.revoked_at))),
        }
    return {"counts": api.counts(), "statuses": statuses, "files": media_files(api)}


def detail_text(body: dict) -> str:
    """`detail` as one string: FastAPI's 422 list becomes 'loc: msg | loc: msg'."""
    detail = body["detail"]
    if isinstance(detail, str):
        return detail
    assert isinstance(detail, list) and detail, body
    return " | ".join(f"{'.'.join(str(x) for x in error['loc'])}: {error['msg']}" for error in detail)


def send_rejected(api: Api, request: dict, status: int, fragment: str, before: dict | None = None) -> httpx.Response:
    before = snapshot(api) if before is None else before
    response = api.client.request(**request)
    assert response.status_code == status, (
        f"{request['method']} {request['url']}: {response.status_code} {response.text}"
    )
    body = response.json()
    assert "detail" in body and body["detail"], body
    assert fragment.lower() in detail_text(body).lower(), f"{fragment!r} not in {detail_text(body)!r}"
    assert snapshot(api) == before, f"{request['method']} {request['url']} changed the state"
    return response


Build = Callable[[World], dict]


def case(name: str, status: int, fragment: str, build: Build):
    return pytest.param(build, status, fragment, id=name)


def run_case(world: World, build: Build, status: int, fragment: str) -> httpx.Response:
    request = build(world)  # makes what the case needs, before the snapshot
    return send_rejected(world.api, request, status, fragment)


# --- authentication, on every /api/v1 endpoint --------------------------------------------


def every_endpoint(w: World) -> Iterator[dict]:
    """One otherwise good request per /api/v1 endpoint (no Authorization header yet)."""
    seg = [{"start_step": 0, "length": 2}, {"start_step": 5, "length": 2}]
    yield w.req("GET", "/api/v1/me", None)
    yield w.req("POST", "/api/v1/annotators", None, json={"name": "bob", "role": "labeler"})
    yield w.req("GET", "/api/v1/annotators", None)
    yield w.req("POST", f"/api/v1/annotators/{w.admin_id}/revoke", None)
    yield w.req("POST", "/api/v1/runs", None, json={"env": "walker_walk", "method": "duo"})
    yield w.req("GET", "/api/v1/runs", None)
    yield w.req("GET", f"/api/v1/runs/{w.run}", None)
    yield w.req("PATCH", f"/api/v1/runs/{w.run}", None, json={"status": "finished"})
    yield w.req("POST", f"/api/v1/runs/{w.run}/metrics", None, json={"step": 1, "values": {"loss": 1.0}})
    yield w.req("GET", f"/api/v1/runs/{w.run}/metrics", None)
    yield w.req("POST", f"/api/v1/runs/{w.run}/batches", None, json={"queries": [{"segments": seg}]})
    yield w.req("GET", f"/api/v1/runs/{w.run}/batches", None)
    yield w.req("GET", f"/api/v1/runs/{w.run}/labels", None)
    yield w.req("GET", f"/api/v1/runs/{w.run}/export", None)
    yield w.req("GET", f"/api/v1/batches/{w.batch}", None)
    yield w.req("POST", f"/api/v1/batches/{w.batch}/close", None)
    yield w.req("GET", f"/api/v1/runs/{w.run}/stats", None)
    yield w.req("PUT", f"/api/v1/runs/{w.run}/progress", None, json={"step": 10, "updates": 9})
    yield w.req("PUT", f"/api/v1/runs/{w.run}/instructions", None, json={"instructions": "Prefer the upright one."})
    yield w.req("GET", f"/api/v1/runs/{w.run}/instructions", None)
    yield w.req("GET", f"/api/v1/runs/{w.run}/pace", None)
    yield w.req(
        "PUT",
        f"/api/v1/runs/{w.run}/evaluations/5000/video?queries=10&labels=10",
        None,
        content=fake_mp4("policy"),
        headers={"Content-Type": "video/mp4"},
    )
    yield w.req("GET", f"/api/v1/runs/{w.run}/evaluations", None)
    yield w.req("GET", "/api/v1/queries/next", None)
    yield w.req("GET", "/api/v1/queries/waiting", None)
    yield w.req("POST", f"/api/v1/queries/{w.leased}/labels", None, json={"choice": "left"})
    yield w.upload(w.pending, "left", who=None)


BAD_AUTH = [
    pytest.param(None, "missing token", id="no-token"),
    pytest.param("Bearer not-a-token", "unknown or revoked token", id="wrong-token"),
    pytest.param("revoked", "unknown or revoked token", id="revoked-token"),
    pytest.param("Token abc", "must be 'Bearer <token>'", id="wrong-scheme"),
    pytest.param("Bearer", "must be 'Bearer <token>'", id="scheme-only"),
    pytest.param("Bearer    ", "must be 'Bearer <token>'", id="blank-token"),
    pytest.param("rlhf_abc", "must be 'Bearer <token>'", id="token-without-scheme"),
    pytest.param("Basic dXNlcjpwYXNz", "must be 'Bearer <token>'", id="basic-auth"),
]


@pytest.mark.parametrize(("authorization", "fragment"), BAD_AUTH)
def test_every_endpoint_rejects_bad_credentials(world, authorization, fragment):
    api = world.api
    if authorization == "revoked":
        authorization = f"Bearer {world.revoked}"
    requests = list(every_endpoint(world))
    before = snapshot(api)
    for request in requests:
        if authorization is not None:
            request["headers"]["Authorization"] = authorization
        response = send_rejected(api, request, 401, fragment, before)
        assert response.headers["www-authenticate"] == "Bearer"


def test_a_wrong_session_cookie_is_401(world):
    api = world.api
    requests = list(every_endpoint(world))
    before = snapshot(api)
    for request in requests:
        api.client.cookies.set("rlhf_session", "1.0.99999999999.forged")
        try:
            send_rejected(api, request, 401, "session has expired or is invalid", before)
        finally:
            api.client.cookies.clear()


@pytest.mark.parametrize(
    "value",
    [
        b"1.0.9999999999.\xc3\xa9",
        "\u00b2.0.9999999999.abc".encode(),
        b"1.0.\xb2\xb2.abc",
        b"9" * 5000 + b".0.9999999999.abc",
        b"1." + b"9" * 5000 + b".9999999999.abc",
    ],
)
def test_a_session_cookie_beyond_ascii_or_too_long_is_401_not_500(world, value):
    response = world.api.client.get("/api/v1/me", headers={"cookie": b"rlhf_session=" + value})
    assert response.status_code == 401 and "session has expired or is invalid" in response.text


def test_a_video_signature_beyond_ascii_is_403_not_500(world):
    response = world.api.client.get(f"/media/{'a' * 64}", params={"exp": 9999999999, "sig": "\u00e9"})
    assert response.status_code == 403 and "invalid or has expired" in response.json()["detail"]


# --- wrong role ---------------------------------------------------------------------------

NEEDS = "may not do this; needs one of"

ROLE_CASES = [
    case(
        "labeler-creates-run",
        403,
        "role 'labeler' " + NEEDS,
        lambda w: w.req("POST", "/api/v1/runs", "labeler", json={"env": "walker_walk", "method": "duo"}),
    ),
    case(
        "teacher-creates-run",
        403,
        "role 'teacher' " + NEEDS,
        lambda w: w.req("POST", "/api/v1/runs", "teacher", json={"env": "walker_walk", "method": "duo"}),
    ),
    case("labeler-lists-runs", 403, "role 'labeler'", lambda w: w.req("GET", "/api/v1/runs", "labeler")),
    case("labeler-reads-run", 403, "role 'labeler'", lambda w: w.req("GET", f"/api/v1/runs/{w.run}", "labeler")),
    case(
        "labeler-finishes-run",
        403,
        "role 'labeler'",
        lambda w: w.req("PATCH", f"/api/v1/runs/{w.run}", "labeler", json={"status": "finished"}),
    ),
    case(
        "labeler-posts-metrics",
        403,
        "role 'labeler'",
        lambda w: w.req("POST", f"/api/v1/runs/{w.run}/metrics", "labeler", json={"step": 1, "values": {"x": 1}}),
    ),
    case(
        "labeler-reads-metrics",
        403,
        "role 'labeler'",
        lambda w: w.req("GET", f"/api/v1/runs/{w.run}/metrics", "labeler"),
    ),
    case(
        "teacher-posts-batch",
        403,
        "role 'teacher'",
        lambda w: w.req(
            "POST",
            f"/api/v1/runs/{w.run}/batches",
            "teacher",
            json={"queries": [{"segments": [{"start_step": 0, "length": 1}] * 2}]},
        ),
    ),
    case(
        "labeler-lists-batches",
        403,
        "role 'labeler'",
        lambda w: w.req("GET", f"/api/v1/runs/{w.run}/batches", "labeler"),
    ),
    case(
        "labeler-reads-label-feed",
        403,
        "role 'labeler'",
        lambda w: w.req("GET", f"/api/v1/runs/{w.run}/labels", "labeler"),
    ),
    case(
        "teacher-reads-label-feed",
        403,
        "role 'teacher'",
        lambda w: w.req("GET", f"/api/v1/runs/{w.run}/labels", "teacher"),
    ),
    case(
        "labeler-exports",
        403,
        "role 'labeler' " + NEEDS + ": admin",
        lambda w: w.req("GET", f"/api/v1/runs/{w.run}/export", "labeler"),
    ),
    case(
        "trainer-exports",
        403,
        "role 'trainer' " + NEEDS + ": admin",
        lambda w: w.req("GET", f"/api/v1/runs/{w.run}/export", "trainer"),
    ),
    case("labeler-reads-batch", 403, "role 'labeler'", lambda w: w.req("GET", f"/api/v1/batches/{w.batch}", "labeler")),
    case(
        "labeler-closes-batch",
        403,
        "role 'labeler'",
        lambda w: w.req("POST", f"/api/v1/batches/{w.batch}/close", "labeler"),
    ),
    case(
        "trainer-calls-next", 403, "role 'trainer' " + NEEDS, lambda w: w.req("GET", "/api/v1/queries/next", "trainer")
    ),
    case(
        "trainer-posts-label",
        403,
        "role 'trainer'",
        lambda w: w.req("POST", f"/api/v1/queries/{w.unassigned}/labels", "trainer", json={"choice": "left"}),
    ),
    case("labeler-uploads-video", 403, "role 'labeler'", lambda w: w.upload(w.pending, who="labeler")),
    case(
        "trainer-creates-annotator",
        403,
        "role 'trainer' " + NEEDS + ": admin",
        lambda w: w.req("POST", "/api/v1/annotators", "trainer", json={"name": "mallory", "role": "admin"}),
    ),
    case(
        "labeler-creates-annotator",
        403,
        "role 'labeler'",
        lambda w: w.req("POST", "/api/v1/annotators", "labeler", json={"name": "mallory", "role": "labeler"}),
    ),
    case("trainer-lists-annotators", 403, "role 'trainer'", lambda w: w.req("GET", "/api/v1/annotators", "trainer")),
    case(
        "labeler-revokes",
        403,
        "role 'labeler'",
        lambda w: w.req("POST", f"/api/v1/annotators/{w.admin_id}/revoke", "labeler"),
    ),
    # a trainer and another trainer's things
    case(
        "trainer-reads-other-run",
        403,
        "belongs to another trainer",
        lambda w: w.req("GET", f"/api/v1/runs/{w.other_run}"),
    ),
    case(
        "trainer-finishes-other-run",
        403,
        "belongs to another trainer",
        lambda w: w.req("PATCH", f"/api/v1/runs/{w.other_run}", json={"status": "stopped"}),
    ),
    case(
        "trainer-posts-other-metrics",
        403,
        "belongs to another trainer",
        lambda w: w.req("POST", f"/api/v1/runs/{w.other_run}/metrics", json={"step": 1, "values": {"x": 1}}),
    ),
    case(
        "trainer-posts-other-batch",
        403,
        "belongs to another trainer",
        lambda w: w.req(
            "POST",
            f"/api/v1/runs/{w.other_run}/batches",
            json={"queries": [{"segments": [{"start_step": 0, "length": 1}] * 2}]},
        ),
    ),
    case(
        "trainer-reads-other-feed",
        403,
        "belongs to another trainer",
        lambda w: w.req("GET", f"/api/v1/runs/{w.other_run}/labels"),
    ),
    case("trainer-uploads-to-other-query", 403, "belongs to another trainer", lambda w: w.upload(w.other_query)),
    case(
        "other-trainer-reads-batch",
        403,
        "belongs to another trainer",
        lambda w: w.req("GET", f"/api/v1/batches/{w.batch}", "other_trainer"),
    ),
    case(
        "other-trainer-closes-batch",
        403,
        "belongs to another trainer",
        lambda w: w.req("POST", f"/api/v1/batches/{w.batch}/close", "other_trainer"),
    ),
    case(
        "labeler-reports-progress",
        403,
        "role 'labeler'",
        lambda w: w.req("PUT", f"/api/v1/runs/{w.run}/progress", "labeler", json={"step": 1, "updates": 1}),
    ),
    case(
        "trainer-reports-other-progress",
        403,
        "belongs to another trainer",
        lambda w: w.req("PUT", f"/api/v1/runs/{w.other_run}/progress", json={"step": 1, "updates": 1}),
    ),
    case("teacher-reads-pace", 403, "role 'teacher'", lambda w: w.req("GET", f"/api/v1/runs/{w.run}/pace", "teacher")),
    case(
        "trainer-reads-other-pace",
        403,
        "belongs to another trainer",
        lambda w: w.req("GET", f"/api/v1/runs/{w.other_run}/pace"),
    ),
]


@pytest.mark.parametrize(("build", "status", "fragment"), ROLE_CASES)
def test_wrong_role(world, build, status, fragment):
    run_case(world, build, status, fragment)


# --- path and query parameters: wrong types, unknown ids ------------------------------------

NOT_INT = "Input should be a valid integer"

ID_CASES = [
    case("run-id-string", 422, "path.run_id: " + NOT_INT, lambda w: w.req("GET", "/api/v1/runs/abc")),
    case("run-id-float", 422, "path.run_id: " + NOT_INT, lambda w: w.req("GET", "/api/v1/runs/1.5")),
    case("run-id-unknown", 404, f"run {MISSING} does not exist", lambda w: w.req("GET", f"/api/v1/runs/{MISSING}")),
    case(
        "run-id-zero",
        422,
        "path.run_id: Input should be greater than or equal to 1",
        lambda w: w.req("GET", "/api/v1/runs/0"),
    ),
    case("run-id-past-int32", 422, "path.run_id: " + TOO_BIG, lambda w: w.req("GET", f"/api/v1/runs/{INT32_MAX + 1}")),
    case("run-id-past-int64", 422, "path.run_id: " + TOO_BIG, lambda w: w.req("GET", f"/api/v1/runs/{BIG}")),
    case(
        "patch-unknown-run",
        404,
        f"run {MISSING} does not exist",
        lambda w: w.req("PATCH", f"/api/v1/runs/{MISSING}", json={"status": "finished"}),
    ),
    case(
        "metrics-unknown-run",
        404,
        f"run {MISSING} does not exist",
        lambda w: w.req("POST", f"/api/v1/runs/{MISSING}/metrics", json={"step": 1, "values": {"x": 1}}),
    ),
    case(
        "metrics-run-id-string",
        422,
        "path.run_id: " + NOT_INT,
        lambda w: w.req("POST", "/api/v1/runs/one/metrics", json={"step": 1, "values": {"x": 1}}),
    ),
    case(
        "read-metrics-unknown-run",
        404,
        f"run {MISSING} does not exist",
        lambda w: w.req("GET", f"/api/v1/runs/{MISSING}/metrics"),
    ),
    case(
        "batch-unknown-run",
        404,
        f"run {MISSING} does not exist",
        lambda w: w.req(
            "POST",
            f"/api/v1/runs/{MISSING}/batches",
            json={"queries": [{"segments": [{"start_step": 0, "length": 1}] * 2}]},
        ),
    ),
    case(
        "batch-huge-run-id",
        422,
        "path.run_id: " + TOO_BIG,
        lambda w: w.req(
            "POST",
            f"/api/v1/runs/{BIG}/batches",
            json={"queries": [{"segments": [{"start_step": 0, "length": 1}] * 2}]},
        ),
    ),
    case(
        "list-batches-unknown-run",
        404,
        f"run {MISSING} does not exist",
        lambda w: w.req("GET", f"/api/v1/runs/{MISSING}/batches"),
    ),
    case(
        "feed-unknown-run",
        404,
        f"run {MISSING} does not exist",
        lambda w: w.req("GET", f"/api/v1/runs/{MISSING}/labels"),
    ),
    case("feed-run-id-string", 422, "path.run_id: " + NOT_INT, lambda w: w.req("GET", "/api/v1/runs/x/labels")),
    case(
        "feed-after-negative",
        422,
        "query.after: Input should be greater than or equal to 0",
        lambda w: w.req("GET", f"/api/v1/runs/{w.run}/labels", params={"after": -1}),
    ),
    case(
        "feed-after-string",
        422,
        "query.after: " + NOT_INT,
        lambda w: w.req("GET", f"/api/v1/runs/{w.run}/labels", params={"after": "latest"}),
    ),
    case(
        "feed-after-huge",
        422,
        "query.after: " + TOO_BIG,
        lambda w: w.req("GET", f"/api/v1/runs/{w.run}/labels", params={"after": INT32_MAX + 1}),
    ),
    case(
        "feed-limit-zero",
        422,
        "query.limit: Input should be greater than or equal to 1",
        lambda w: w.req("GET", f"/api/v1/runs/{w.run}/labels", params={"limit": 0}),
    ),
    case(
        "feed-limit-too-big",
        422,
        "query.limit: Input should be less than or equal to 10000",
        lambda w: w.req("GET", f"/api/v1/runs/{w.run}/labels", params={"limit": 10_001}),
    ),
    case(
        "progress-unknown-run",
        404,
        f"run {MISSING} does not exist",
        lambda w: w.req("PUT", f"/api/v1/runs/{MISSING}/progress", json={"step": 1, "updates": 1}),
    ),
    case(
        "progress-negative-step",
        422,
        "body.step: Input should be greater than or equal to 0",
        lambda w: w.req("PUT", f"/api/v1/runs/{w.run}/progress", json={"step": -5, "updates": 1}),
    ),
    case(
        "progress-of-a-finished-run",
        409,
        "is finished: it takes no progress reports",
        lambda w: w.req("PUT", f"/api/v1/runs/{w.finished_run}/progress", json={"step": 1, "updates": 1}),
    ),
    case(
        "pace-unknown-run", 404, f"run {MISSING} does not exist", lambda w: w.req("GET", f"/api/v1/runs/{MISSING}/pace")
    ),
    case(
        "pace-window-too-short",
        422,
        "query.window_s: Input should be greater than or equal to 60",
        lambda w: w.req("GET", f"/api/v1/runs/{w.run}/pace", params={"window_s": 1}),
    ),
    case(
        "export-unknown-run",
        404,
        f"run {MISSING} does not exist",
        lambda w: w.req("GET", f"/api/v1/runs/{MISSING}/export", "admin"),
    ),
    case(
        "export-run-id-string", 422, "path.run_id: " + NOT_INT, lambda w: w.req("GET", "/api/v1/runs/x/export", "admin")
    ),
    case("batch-id-string", 422, "path.batch_id: " + NOT_INT, lambda w: w.req("GET", "/api/v1/batches/first")),
    case(
        "batch-id-unknown", 404, f"batch {MISSING} does not exist", lambda w: w.req("GET", f"/api/v1/batches/{MISSING}")
    ),
    case("batch-id-huge", 422, "path.batch_id: " + TOO_BIG, lambda w: w.req("GET", f"/api/v1/batches/{BIG}")),
    case(
        "close-unknown-batch",
        404,
        f"batch {MISSING} does not exist",
        lambda w: w.req("POST", f"/api/v1/batches/{MISSING}/close"),
    ),
    case(
        "next-run-id-string",
        422,
        "query.run_id: " + NOT_INT,
        lambda w: w.req("GET", "/api/v1/queries/next", "labeler", params={"run_id": "latest"}),
    ),
    case(
        "next-run-id-zero",
        422,
        "query.run_id: Input should be greater than or equal to 1",
        lambda w: w.req("GET", "/api/v1/queries/next", "labeler", params={"run_id": 0}),
    ),
    case(
        "next-run-id-huge",
        422,
        "query.run_id: " + TOO_BIG,
        lambda w: w.req("GET", "/api/v1/queries/next", "labeler", params={"run_id": BIG}),
    ),
    case(
        "next-unknown-run",
        404,
        f"run {MISSING} does not exist",
        lambda w: w.req("GET", "/api/v1/queries/next", "labeler", params={"run_id": MISSING}),
    ),
    case(
        "label-query-id-string",
        422,
        "path.query_id: " + NOT_INT,
        lambda w: w.req("POST", "/api/v1/queries/abc/labels", "labeler", json={"choice": "left"}),
    ),
    case(
        "label-unknown-query",
        404,
        f"query {MISSING} does not exist",
        lambda w: w.req("POST", f"/api/v1/queries/{MISSING}/labels", "labeler", json={"choice": "left"}),
    ),
    case(
        "label-huge-query-id",
        422,
        "path.query_id: " + TOO_BIG,
        lambda w: w.req("POST", f"/api/v1/queries/{BIG}/labels", "labeler", json={"choice": "left"}),
    ),
    case(
        "revoke-id-string",
        422,
        "path.annotator_id: " + NOT_INT,
        lambda w: w.req("POST", "/api/v1/annotators/bob/revoke", "admin"),
    ),
    case(
        "revoke-unknown-annotator",
        404,
        f"annotator {MISSING} does not exist",
        lambda w: w.req("POST", f"/api/v1/annotators/{MISSING}/revoke", "admin"),
    ),
    case(
        "revoke-huge-annotator-id",
        422,
        "path.annotator_id: " + TOO_BIG,
        lambda w: w.req("POST", f"/api/v1/annotators/{BIG}/revoke", "admin"),
    ),
    case("unknown-path", 404, "Not Found", lambda w: w.req("GET", "/api/v1/nothing-here")),
]


@pytest.mark.parametrize(("build", "status", "fragment"), ID_CASES)
def test_bad_or_unknown_ids(world, build, status, fragment):
    run_case(world, build, status, fragment)


# --- bodies: annotators and runs --------------------------------------------------------------

EXTRA = "Extra inputs are not permitted"
REQUIRED = "Field required"
NAME_RULE = "must start with a letter or digit and use only letters, digits"
RUN = {"env": "walker_walk", "method": "duo"}


def post_run(body: Any) -> Build:
    return lambda w: w.req("POST", "/api/v1/runs", json=body)


def post_annotator(body: Any) -> Build:
    return lambda w: w.req("POST", "/api/v1/annotators", "admin", json=body)


BODY_CASES = [
    # annotators
    case(
        "annotator-name-dotdot-path",
        422,
        "body.name: Value error, " + NAME_RULE,
        post_annotator({"name": "../etc/passwd", "role": "labeler"}),
    ),
    case(
        "annotator-name-slash",
        422,
        "body.name: Value error, " + NAME_RULE,
        post_annotator({"name": "a/b", "role": "labeler"}),
    ),
    case(
        "annotator-name-backslash", 422, "body.name: Value error", post_annotator({"name": "a\\b", "role": "labeler"})
    ),
    case(
        "annotator-name-newline", 422, "body.name: Value error", post_annotator({"name": "alice\n", "role": "labeler"})
    ),
    case("annotator-name-nul", 422, "body.name: Value error", post_annotator({"name": "al\x00ice", "role": "labeler"})),
    case(
        "annotator-name-empty",
        422,
        "body.name: String should have at least 1 character",
        post_annotator({"name": "", "role": "labeler"}),
    ),
    case(
        "annotator-name-too-long",
        422,
        "body.name: String should have at most 64 characters",
        post_annotator({"name": "a" * 65, "role": "labeler"}),
    ),
    case(
        "annotator-name-not-string",
        422,
        "body.name: Input should be a valid string",
        post_annotator({"name": 7, "role": "labeler"}),
    ),
    case(
        "annotator-unknown-role",
        422,
        "body.role: Input should be 'admin', 'trainer', 'labeler' or 'teacher'",
        post_annotator({"name": "bob", "role": "root"}),
    ),
    case("annotator-missing-role", 422, "body.role: " + REQUIRED, post_annotator({"name": "bob"})),
    case(
        "annotator-extra-field",
        422,
        "body.token: " + EXTRA,
        post_annotator({"name": "bob", "role": "labeler", "token": "rlhf_mine"}),
    ),
    case(
        "annotator-body-list",
        422,
        "body: Input should be a valid dictionary",
        post_annotator([{"name": "bob", "role": "labeler"}]),
    ),
    case(
        "annotator-revoke-self",
        409,
        "cannot revoke their own token",
        lambda w: w.req("POST", f"/api/v1/annotators/{w.admin_id}/revoke", "admin"),
    ),
    case(
        "annotator-revoke-twice",
        409,
        "already revoked",
        lambda w: w.req("POST", f"/api/v1/annotators/{w.revoked_annotator['id']}/revoke", "admin"),
    ),
    # runs
    case(
        "run-name-dotdot-path", 422, "body.name: Value error, " + NAME_RULE, post_run({**RUN, "name": "../etc/passwd"})
    ),
    case("run-name-slash", 422, "body.name: Value error, " + NAME_RULE, post_run({**RUN, "name": "a/b"})),
    case("run-name-dotdot", 422, "body.name: Value error", post_run({**RUN, "name": "x..y"})),
    case("run-name-newline", 422, "body.name: Value error", post_run({**RUN, "name": "run\n"})),
    case("run-env-slash", 422, "body.env: Value error, " + NAME_RULE, post_run({**RUN, "env": "/tmp/env"})),
    case("run-method-leading-dot", 422, "body.method: Value error", post_run({**RUN, "method": ".hidden"})),
    case("run-missing-env", 422, "body.env: " + REQUIRED, post_run({"method": "duo"})),
    case("run-extra-field", 422, "body.owner_id: " + EXTRA, post_run({**RUN, "owner_id": 1})),
    case("run-body-list", 422, "body: Input should be a valid dictionary", post_run([RUN])),
    case("run-body-string", 422, "body: Input should be a valid dictionary", post_run("walker_walk")),
    case(
        "run-config-list", 422, "body.config: Input should be a valid dictionary", post_run({**RUN, "config": [1, 2]})
    ),
    case(
        "run-labels-per-query-string",
        422,
        "body.labels_per_query: " + NOT_INT,
        post_run({**RUN, "labels_per_query": "two"}),
    ),
    case(
        "run-labels-per-query-zero",
        422,
        "body.labels_per_query: Input should be greater than or equal to 1",
        post_run({**RUN, "labels_per_query": 0}),
    ),
    case(
        "run-max-skips-too-big",
        422,
        "body.max_skips: Input should be less than or equal to 100",
        post_run({**RUN, "max_skips": 101}),
    ),
    case(
        "run-config-nan",
        422,
        "body.config: Value error, must be JSON without NaN or infinity",
        lambda w: w.raw("POST", "/api/v1/runs", '{"env": "walker_walk", "method": "duo", "config": {"lr": NaN}}'),
    ),
    case(
        "run-config-too-large",
        422,
        "body.config: Value error, too large",
        post_run({**RUN, "config": {"x": "y" * 70_000}}),
    ),
    case(
        "run-broken-json", 422, "JSON decode error", lambda w: w.raw("POST", "/api/v1/runs", '{"env": "walker_walk",')
    ),
    # found by test_fuzz: FastAPI answered these two with a bare 400, which the contract has not
    case(
        "run-body-not-utf8",
        422,
        "body: JSON decode error",
        lambda w: w.req("POST", "/api/v1/runs", content=b'{"env": "walker_\xff", "method": "duo"}', headers=JSON_TYPE),
    ),
    case(
        "run-body-nested-too-deeply",
        422,
        "body: JSON decode error",
        lambda w: w.raw("POST", "/api/v1/runs", "[" * 100_000),
    ),
    case("run-empty-body", 422, "body: " + REQUIRED, lambda w: w.req("POST", "/api/v1/runs")),
    case(
        "patch-run-unknown-status",
        422,
        "body.status: Input should be 'running', 'finished', 'failed' or 'stopped'",
        lambda w: w.req("PATCH", f"/api/v1/runs/{w.run}", json={"status": "done"}),
    ),
    case(
        "patch-run-extra-field",
        422,
        "body.name: " + EXTRA,
        lambda w: w.req("PATCH", f"/api/v1/runs/{w.run}", json={"status": "finished", "name": "renamed"}),
    ),
    case(
        "patch-run-list",
        422,
        "body: Input should be a valid dictionary",
        lambda w: w.req("PATCH", f"/api/v1/runs/{w.run}", json=["finished"]),
    ),
]


@pytest.mark.parametrize(("build", "status", "fragment"), BODY_CASES)
def test_bad_annotator_and_run_bodies(world, build, status, fragment):
    run_case(world, build, status, fragment)


# --- bodies: metrics ----------------------------------------------------------------------------


def post_metrics(body: Any) -> Build:
    return lambda w: w.req("POST", f"/api/v1/runs/{w.run}/metrics", json=body)


def raw_metrics(text: str) -> Build:
    return lambda w: w.raw("POST", f"/api/v1/runs/{w.run}/metrics", text)


FINITE = "Input should be a finite number"

METRIC_CASES = [
    case("step-string", 422, "body.step: " + NOT_INT, post_metrics({"step": "ten", "values": {"loss": 1.0}})),
    case(
        "step-fraction",
        422,
        "body.step: Input should be a valid integer, got a number with a fractional part",
        post_metrics({"step": 1.5, "values": {"loss": 1.0}}),
    ),
    case(
        "step-negative",
        422,
        "body.step: Input should be greater than or equal to 0",
        post_metrics({"step": -1, "values": {"loss": 1.0}}),
    ),
    case("step-too-big", 422, "body.step: " + TOO_BIG, post_metrics({"step": INT32_MAX + 1, "values": {"loss": 1.0}})),
    case("step-missing", 422, "body.step: " + REQUIRED, post_metrics({"values": {"loss": 1.0}})),
    case(
        "values-list",
        422,
        "body.values: Input should be a valid dictionary",
        post_metrics({"step": 1, "values": [["loss", 1.0]]}),
    ),
    case(
        "values-empty",
        422,
        "body.values: Dictionary should have at least 1 item",
        post_metrics({"step": 1, "values": {}}),
    ),
    case(
        "value-string",
        422,
        "body.values.loss: Input should be a valid number",
        post_metrics({"step": 1, "values": {"loss": "high"}}),
    ),
    case("value-nan", 422, "body.values.loss: " + FINITE, raw_metrics('{"step": 1, "values": {"loss": NaN}}')),
    case(
        "value-infinity", 422, "body.values.loss: " + FINITE, raw_metrics('{"step": 1, "values": {"loss": Infinity}}')
    ),
    case("value-minus-infinity", 422, FINITE, raw_metrics('{"step": 1, "values": {"ok": 1, "loss": -Infinity}}')),
    case("value-overflows-to-infinity", 422, FINITE, raw_metrics('{"step": 1, "values": {"loss": 1e999}}')),
    case(
        "metric-name-empty",
        422,
        "String should have at least 1 character",
        post_metrics({"step": 1, "values": {"": 1.0}}),
    ),
    case(
        "metric-name-too-long",
        422,
        "String should have at most 64 characters",
        post_metrics({"step": 1, "values": {"x" * 65: 1.0}}),
    ),
    case(
        "metric-name-nul",
        422,
        "Value error, must not contain control characters",
        post_metrics({"step": 1, "values": {"lo\x00ss": 1.0}}),
    ),
    case(
        "metrics-extra-field",
        422,
        "body.wall_time: " + EXTRA,
        post_metrics({"step": 1, "values": {"loss": 1.0}, "wall_time": 3}),
    ),
    case(
        "metrics-body-list",
        422,
        "body: Input should be a valid dictionary",
        post_metrics([{"step": 1, "values": {"x": 1}}]),
    ),
    case("metrics-empty-body", 422, "body: " + REQUIRED, lambda w: w.req("POST", f"/api/v1/runs/{w.run}/metrics")),
    case(
        "metric-name-newline",
        422,
        "must not contain control characters",
        post_metrics({"step": 1, "values": {"loss\n": 1.0}}),
    ),
    case(
        "read-metrics-name-nul",
        422,
        "query.name.0: Value error, must not contain control characters",
        lambda w: w.req("GET", f"/api/v1/runs/{w.run}/metrics", params={"name": "lo\x00ss"}),
    ),
]


@pytest.mark.parametrize(("build", "status", "fragment"), METRIC_CASES)
def test_bad_metrics(world, build, status, fragment):
    run_case(world, build, status, fragment)


# --- bodies: batches ----------------------------------------------------------------------------


def seg(start: int = 0, length: int = 3, **extra) -> dict:
    return {"start_step": start, "length": length, **extra}


def post_batch(body: Any, run: str = "run", headers: dict | None = None) -> Build:
    return lambda w: w.req("POST", f"/api/v1/runs/{getattr(w, run)}/batches", json=body, headers=headers)


def one_query(*segments: dict, **extra) -> dict:
    return {"queries": [{"segments": list(segments), **extra}]}


GOOD_PAIR = (seg(0), seg(10))

BATCH_CASES = [
    case(
        "one-segment", 422, "body.queries.0.segments: List should have at least 2 items", post_batch(one_query(seg()))
    ),
    case(
        "three-segments",
        422,
        "body.queries.0.segments: List should have at most 2 items",
        post_batch(one_query(seg(0), seg(5), seg(10))),
    ),
    case("zero-queries", 422, "body.queries: List should have at least 1 item", post_batch({"queries": []})),
    case("no-queries-field", 422, "body.queries: " + REQUIRED, post_batch({})),
    case(
        "true-rewards-too-short",
        422,
        "true_rewards has 2 values for a segment of length 3",
        post_batch(one_query(seg(0, 3, true_rewards=[1.0, 0.0]), seg(10))),
    ),
    case(
        "true-rewards-too-long",
        422,
        "true_rewards has 4 values for a segment of length 3",
        post_batch(one_query(seg(0), seg(10, 3, true_rewards=[0.0] * 4))),
    ),
    case(
        "true-rewards-nan",
        422,
        "body.queries.0.segments.0.true_rewards.1: " + FINITE,
        lambda w: w.raw(
            "POST",
            f"/api/v1/runs/{w.run}/batches",
            '{"queries": [{"segments": [{"start_step": 0, "length": 2, "true_rewards": [1.0, NaN]},'
            ' {"start_step": 9, "length": 2}]}]}',
        ),
    ),
    case(
        "true-rewards-strings",
        422,
        "true_rewards.0: Input should be a valid number",
        post_batch(one_query(seg(0, 1, true_rewards=["one"]), seg(10, 1))),
    ),
    case(
        "selection-nan",
        422,
        "body.queries.0.selection: Value error, must be JSON without NaN or infinity",
        lambda w: w.raw(
            "POST",
            f"/api/v1/runs/{w.run}/batches",
            '{"queries": [{"segments": [{"start_step": 0, "length": 2}, {"start_step": 9, "length": 2}],'
            ' "selection": {"score": Infinity}}]}',
        ),
    ),
    case(
        "selection-list",
        422,
        "body.queries.0.selection: Input should be a valid dictionary",
        post_batch(one_query(*GOOD_PAIR, selection=[0.5])),
    ),
    case(
        "length-zero",
        422,
        "segments.0.length: Input should be greater than or equal to 1",
        post_batch(one_query(seg(0, 0), seg(10))),
    ),
    case("length-string", 422, "segments.1.length: " + NOT_INT, post_batch(one_query(seg(0), seg(10, "five")))),
    case(
        "start-step-negative",
        422,
        "segments.0.start_step: Input should be greater than or equal to 0",
        post_batch(one_query(seg(-1), seg(10))),
    ),
    case(
        "start-step-too-big",
        422,
        "segments.0.start_step: " + TOO_BIG,
        post_batch(one_query(seg(INT32_MAX + 1), seg(10))),
    ),
    case(
        "episode-too-big", 422, "segments.0.episode: " + TOO_BIG, post_batch(one_query(seg(0, episode=2**40), seg(10)))
    ),
    case("segment-extra-field", 422, "segments.0.reward: " + EXTRA, post_batch(one_query(seg(0, reward=1.0), seg(10)))),
    case("query-extra-field", 422, "body.queries.0.videos: " + EXTRA, post_batch(one_query(*GOOD_PAIR, videos={}))),
    case("batch-extra-field", 422, "body.index: " + EXTRA, post_batch({**one_query(*GOOD_PAIR), "index": 3})),
    case(
        "batch-step-negative",
        422,
        "body.step: Input should be greater than or equal to 0",
        post_batch({**one_query(*GOOD_PAIR), "step": -1, "updates": 0}),
    ),
    case(
        "batch-withdraw-not-a-flag",
        422,
        "body.withdraw_superseded: Input should be a valid boolean",
        post_batch({**one_query(*GOOD_PAIR), "withdraw_superseded": "all"}),
    ),
    case(
        "segments-object",
        422,
        "body.queries.0.segments: Input should be a valid list",
        post_batch({"queries": [{"segments": {"0": seg(0), "1": seg(10)}}]}),
    ),
    case(
        "queries-object",
        422,
        "body.queries: Input should be a valid list",
        post_batch({"queries": {"segments": list(GOOD_PAIR)}}),
    ),
    case(
        "segment-list",
        422,
        "body.queries.0.segments.0: Input should be a valid dictionary",
        post_batch({"queries": [{"segments": [[0, 3], [10, 3]]}]}),
    ),
    case("body-list", 422, "body: Input should be a valid dictionary", post_batch([{"segments": list(GOOD_PAIR)}])),
    case(
        "too-many-queries",
        422,
        "body.queries: List should have at most 1000 items",
        post_batch({"queries": [{"segments": list(GOOD_PAIR)}] * 1001}),
    ),
    case("empty-body", 422, "body: " + REQUIRED, lambda w: w.req("POST", f"/api/v1/runs/{w.run}/batches")),
    case(
        "broken-json",
        422,
        "JSON decode error",
        lambda w: w.raw("POST", f"/api/v1/runs/{w.run}/batches", '{"queries": ['),
    ),
    case(
        "finished-run",
        409,
        "is finished: it takes no new batches",
        post_batch(one_query(*GOOD_PAIR), run="finished_run"),
    ),
    case(
        "idempotency-key-too-long",
        422,
        "header.idempotency-key: String should have at most 64 characters",
        post_batch(one_query(*GOOD_PAIR), headers={"Idempotency-Key": "k" * 65}),
    ),
    case(
        "idempotency-key-reused-for-other-batch",
        409,
        "was used for a different batch",
        lambda w: (
            w.api.post_batch(w.run, 2, idempotency_key="session-1"),
            w.req(
                "POST",
                f"/api/v1/runs/{w.run}/batches",
                json=one_query(*GOOD_PAIR),
                headers={"Idempotency-Key": "session-1"},
            ),
        )[1],
    ),
]


@pytest.mark.parametrize(("build", "status", "fragment"), BATCH_CASES)
def test_bad_batches(world, build, status, fragment):
    run_case(world, build, status, fragment)


# --- labels -------------------------------------------------------------------------------------


def post_label(query: str, body: Any, who: str = "labeler") -> Build:
    return lambda w: w.req("POST", f"/api/v1/queries/{getattr(w, query)}/labels", who, json=body)


LABEL_CASES = [
    # bodies, on a query the labeler holds (a good label would be stored)
    case(
        "unknown-choice",
        422,
        "body.choice: Input should be 'left', 'right', 'equal' or 'skip'",
        post_label("leased", {"choice": "up"}),
    ),
    case("choice-outcome-word", 422, "body.choice: Input should be", post_label("leased", {"choice": "first"})),
    case("choice-missing", 422, "body.choice: " + REQUIRED, post_label("leased", {"response_ms": 10})),
    case("choice-number", 422, "body.choice: Input should be", post_label("leased", {"choice": 0})),
    case(
        "response-ms-negative",
        422,
        "body.response_ms: Input should be greater than or equal to 0",
        post_label("leased", {"choice": "left", "response_ms": -1}),
    ),
    case(
        "response-ms-string",
        422,
        "body.response_ms: " + NOT_INT,
        post_label("leased", {"choice": "left", "response_ms": "fast"}),
    ),
    case(
        "response-ms-over-a-day",
        422,
        "body.response_ms: Input should be less than or equal to 86400000",
        post_label("leased", {"choice": "left", "response_ms": 10**10}),
    ),
    case(
        "response-ms-nan",
        422,
        "body.response_ms: Input should be a finite number",
        lambda w: w.raw(
            "POST", f"/api/v1/queries/{w.leased}/labels", '{"choice": "left", "response_ms": NaN}', "labeler"
        ),
    ),
    case(
        "label-extra-field", 422, "body.outcome: " + EXTRA, post_label("leased", {"choice": "left", "outcome": "first"})
    ),
    case(
        "label-body-list", 422, "body: Input should be a valid dictionary", post_label("leased", [{"choice": "left"}])
    ),
    case("label-body-string", 422, "body: Input should be a valid dictionary", post_label("leased", "left")),
    case(
        "label-empty-body",
        422,
        "body: " + REQUIRED,
        lambda w: w.req("POST", f"/api/v1/queries/{w.leased}/labels", "labeler"),
    ),
    case(
        "label-broken-json",
        422,
        "JSON decode error",
        lambda w: w.raw("POST", f"/api/v1/queries/{w.leased}/labels", '{"choice": ', "labeler"),
    ),
    # a query that takes no label from this caller
    case("pending-query", 409, "is pending: it takes no labels", post_label("pending", {"choice": "left"})),
    case("expired-after-close", 409, "is expired: it takes no labels", post_label("expired", {"choice": "left"})),
    case(
        "labeled-by-someone-else",
        409,
        "is labeled: it takes no labels",
        post_label("labeled_by_teacher", {"choice": "left"}),
    ),
    case("never-assigned", 409, "is not assigned to you", post_label("unassigned", {"choice": "left"})),
    case("held-by-someone-else", 409, "is not assigned to you", post_label("held_by_teacher", {"choice": "right"})),
    case("repeat-label", 409, "already labeled", post_label("labeled_by_labeler", {"choice": "right"})),
    case("repeat-skip", 409, "already labeled", post_label("labeled_by_labeler", {"choice": "skip"})),
]


@pytest.mark.parametrize(("build", "status", "fragment"), LABEL_CASES)
def test_bad_labels(world, build, status, fragment):
    run_case(world, build, status, fragment)


# --- video uploads ------------------------------------------------------------------------------

UPLOAD_CASES = [
    case("side-unknown", 422, "path.side: Input should be 'left' or 'right'", lambda w: w.upload(w.pending, "top")),
    case("side-first", 422, "path.side: Input should be 'left' or 'right'", lambda w: w.upload(w.pending, "first")),
    case("query-id-string", 422, "path.query_id: " + NOT_INT, lambda w: w.upload("abc")),
    case("unknown-query", 404, f"query {MISSING} does not exist", lambda w: w.upload(MISSING)),
    case("huge-query-id", 422, "path.query_id: " + TOO_BIG, lambda w: w.upload(BIG)),
    case(
        "oversize",
        413,
        f"video of {LIMIT + 1} bytes exceeds the limit of {LIMIT} bytes",
        lambda w: w.upload(w.pending, data=fake_mp4("big", LIMIT + 1)),
    ),
    case(
        "oversize-webm",
        413,
        f"exceeds the limit of {LIMIT} bytes",
        lambda w: w.upload(w.pending, data=WEBM_HEAD + b"x" * LIMIT, content_type="video/webm"),
    ),
    case(
        "text-content-type",
        415,
        "Content-Type must be one of video/mp4, video/webm; got 'text/plain'",
        lambda w: w.upload(w.pending, content_type="text/plain"),
    ),
    case(
        "json-content-type",
        415,
        "got 'application/json'",
        lambda w: w.upload(w.pending, content_type="application/json"),
    ),
    case("no-content-type", 415, "got 'none'", lambda w: w.upload(w.pending, content_type=None)),
    case(
        "not-a-video",
        415,
        "the body is not an MP4 or WebM video (declared video/mp4)",
        lambda w: w.upload(w.pending, data=b"#!/bin/sh\nrm -rf /\n" * 20),
    ),
    case(
        "png-as-webm",
        415,
        "not an MP4 or WebM video (declared video/webm)",
        lambda w: w.upload(w.pending, data=b"\x89PNG\r\n\x1a\n" + b"\x00" * 100, content_type="video/webm"),
    ),
    case(
        "mp4-declared-webm",
        415,
        "the body is video/mp4 but Content-Type says video/webm",
        lambda w: w.upload(w.pending, content_type="video/webm"),
    ),
    case(
        "webm-declared-mp4",
        415,
        "the body is video/webm but Content-Type says video/mp4",
        lambda w: w.upload(w.pending, data=WEBM_HEAD + b"x" * 100),
    ),
    case(
        "heic-image-as-mp4",
        415,
        "the body is not an MP4 or WebM video (declared video/mp4)",
        lambda w: w.upload(w.pending, data=b"\x00\x00\x00\x18ftypheic\x00\x00\x00\x00mif1heic" + b"\x00" * 100),
    ),
    case(
        "avif-image-as-mp4",
        415,
        "not an MP4 or WebM video",
        lambda w: w.upload(w.pending, data=b"\x00\x00\x00\x1cftypavif\x00\x00\x00\x00avifmif1" + b"\x00" * 100),
    ),
    case("too-short-to-sniff", 415, "not an MP4 or WebM video", lambda w: w.upload(w.pending, data=b"\x00\x00\x00")),
    case("empty-body", 422, "empty body", lambda w: w.upload(w.pending, data=b"")),
    case(
        "replace-video-of-ready-query",
        409,
        "its videos can no longer change",
        lambda w: w.upload(w.unassigned, "right"),
    ),
    case(
        "replace-video-of-expired-query",
        409,
        "is expired: its videos can no longer change",
        lambda w: w.upload(w.expired, "left"),
    ),
]


@pytest.mark.parametrize(("build", "status", "fragment"), UPLOAD_CASES)
def test_bad_uploads(world, build, status, fragment):
    run_case(world, build, status, fragment)


def test_oversize_chunked_upload_without_content_length(world):
    """No Content-Length to refuse up front: the service counts the bytes as they arrive."""
    data = fake_mp4("big", 3 * LIMIT)

    def chunks() -> Iterator[bytes]:
        for i in range(0, len(data), 8192):
            yield data[i : i + 8192]

    # "video exceeds ...", not the up-front check's "video of N bytes exceeds ..."
    response = run_case(
        world, lambda w: w.upload(w.pending, data=chunks()), 413, f"video exceeds the limit of {LIMIT} bytes"
    )
    assert "content-length" not in response.request.headers
    assert response.request.headers["transfer-encoding"] == "chunked"


def test_oversize_stream_is_cut_off_at_the_limit(world):
    """Over raw ASGI, a body that would go on for ever: the service stops reading once past the limit.

    (The TestClient hands the app a chunked body in one piece; this sends it 8 KiB at a time.)"""
    api, chunk, offered = world.api, b"\0" * 8192, 1000
    path = f"/api/v1/queries/{world.pending}/videos/left"
    head = fake_mp4("stream", len(chunk))
    received, messages = 0, []

    async def receive() -> dict:
        nonlocal received
        received += 1
        body = head if received == 1 else chunk
        return {"type": "http.request", "body": body, "more_body": received < offered}

    async def send(message: dict) -> None:
        messages.append(message)

    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "PUT",
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "root_path": "",
        "headers": [
            (b"host", b"testserver"),
            (b"authorization", f"Bearer {api.trainer}".encode()),
            (b"content-type", b"video/mp4"),
            (b"transfer-encoding", b"chunked"),
        ],
        "client": ("127.0.0.1", 50000),
        "server": ("testserver", 80),
        "state": {},
    }
    before = snapshot(api)
    asyncio.run(api.client.app(scope, receive, send))
    start = next(m for m in messages if m["type"] == "http.response.start")
    body = json.loads(b"".join(m.get("body", b"") for m in messages if m["type"] == "http.response.body"))
    assert start["status"] == 413 and f"video exceeds the limit of {LIMIT} bytes" in body["detail"], body
    assert received == LIMIT // len(chunk) + 1, f"read {received} chunks of {offered} for a limit of {LIMIT} bytes"
    assert snapshot(api) == before


def test_every_endpoint_is_covered(world):
    """`every_endpoint` (the 401 tests) names each /api/v1 route of the app: a new route must join it."""
    requests = list(every_endpoint(world))
    public = {"/api/v1/session"}  # logging in and out need no credentials (tested in test_webui_api)
    paths = {
        p: methods
        for p, methods in world.client.app.openapi()["paths"].items()
        if p.startswith("/api/v1") and p not in public
    }
    assert len(paths) >= 12, paths
    for path, methods in paths.items():
        pattern = re.compile(re.sub(r"\{[^}]+\}", "[^/]+", path))
        for method in methods:
            assert any(r["method"] == method.upper() and pattern.fullmatch(r["url"].split("?")[0]) for r in requests), (
                f"{method.upper()} {path} is missing from every_endpoint()"
            )


# --- signed media URLs ------------------------------------------------------------------------

FUTURE = int(time.time()) + 3600

MEDIA_CASES = [
    case(
        "forged-signature",
        403,
        "the video link is invalid or has expired",
        lambda w: w.req("GET", w.video_url.replace("sig=", "sig=0"), None),
    ),
    case(
        "signature-of-another-video",
        403,
        "invalid or has expired",
        lambda w: w.req("GET", w.media_url(w.video_sha, FUTURE, w.client.app.state.media.sign("0" * 64, FUTURE)), None),
    ),
    case(
        "moved-expiry",
        403,
        "invalid or has expired",
        lambda w: w.req("GET", w.media_url(w.video_sha, w.video_exp + 1, w.video_sig), None),
    ),
    case(
        "expired-link",
        403,
        "invalid or has expired",
        lambda w: w.req("GET", w.media_url(w.video_sha, int(time.time()) - 60), None),
    ),
    case("unknown-hash", 404, "no such video", lambda w: w.req("GET", w.media_url("ab" * 32, FUTURE), None)),
    case("hash-not-hex", 404, "no such video", lambda w: w.req("GET", w.media_url("zz" * 32, FUTURE), None)),
    case(
        "hash-upper-case", 404, "no such video", lambda w: w.req("GET", w.media_url(w.video_sha.upper(), FUTURE), None)
    ),
    case("hash-too-short", 404, "no such video", lambda w: w.req("GET", w.media_url("abc", FUTURE), None)),
    case(
        "exp-not-a-number",
        422,
        "query.exp: " + NOT_INT,
        lambda w: w.req("GET", f"/media/{w.video_sha}?exp=tomorrow&sig=00", None),
    ),
    case(
        "sig-missing", 422, "query.sig: " + REQUIRED, lambda w: w.req("GET", f"/media/{w.video_sha}?exp={FUTURE}", None)
    ),
    case(
        "sig-too-long",
        422,
        "query.sig: String should have at most 64 characters",
        lambda w: w.req("GET", w.media_url(w.video_sha, FUTURE, "0" * 65), None),
    ),
]


@pytest.mark.parametrize(("build", "status", "fragment"), MEDIA_CASES)
def test_bad_media_links(world, build, status, fragment):
    run_case(world, build, status, fragment)


@pytest.mark.parametrize("site", ["same-site", "cross-site"])
def test_a_session_cookie_from_another_page_is_refused_and_changes_nothing(world, site):
    api = world.api
    login = api.client.post("/api/v1/session", json={"token": api.labeler})
    assert login.status_code == 200
    before = snapshot(api)
    try:
        taken = api.client.get("/api/v1/queries/next", headers={"sec-fetch-site": site})
        assert taken.status_code == 403 and "only from this service's own pages" in taken.json()["detail"]
        assert snapshot(api) == before  # no lease was taken
        assert api.client.get("/api/v1/me", headers={"sec-fetch-site": "same-origin"}).status_code == 200
        assert api.client.get("/api/v1/me").status_code == 200  # a client that does not say
    finally:
        api.client.cookies.clear()
