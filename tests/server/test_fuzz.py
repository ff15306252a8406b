"""Schema-driven fuzzing: Schemathesis generates requests from the service's OpenAPI document.

Every operation of the document (all of /api/v1, /healthz and the signed /media links) gets
generated path and query parameters, headers and bodies, valid and invalid: Schemathesis's
deterministic coverage phase (boundary values, each kind of invalid input, unexpected methods)
and then its positive and negative generation. They go through the real app to a real
database that holds data: runs (one finished, one of another trainer), batches with pending,
ready, leased, labelled and expired queries, stored videos. Ids are aimed at those rows part
of the time (the `before_generate_*` hooks), so that requests get past the 404 to the code
behind it; requests that would spoil a row later operations need (revoking the tokens the
fuzzing uses, closing the batches `next` needs) are pointed at spare rows.

Generated cases are sent as admin, as the role(s) that own the endpoint (trainer; labeler and
teacher) and without a token (refused: 401, or 422 for a body that is not JSON, which FastAPI
reads first), and every response is checked: no 5xx, a status code the document lists for the
operation, a Content-Type it lists, and a body that matches the documented schema. The
upload's video/mp4 and video/webm bodies come from a strategy of our own: a real header and
junk, the other format's header, no header, empty, one over the size limit.

Generation is derandomised, so a run is repeatable. Like the rest of the service suite it runs
on SQLite and on PostgreSQL; the last test checks that on each, every operation answered at
least one request with a success, so the fuzzing does reach the code behind the checks.
"""

from __future__ import annotations

import os
import tempfile
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from pydantic import TypeAdapter, ValidationError
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from server.app import create_app
from server.db import Database, make_engine
from server.settings import Settings
from tests.conftest import fresh_database_url
from tests.server.conftest import MP4_HEAD, WEBM_HEAD, Api, auth, make_token

LIMIT = 64 * 1024  # max_video_bytes of the fuzzed service
# Generated cases per operation, valid and invalid mixed, after the coverage phase's. CI keeps it
# small (the whole file takes ~30 s); RLHF_FUZZ_EXAMPLES=500 digs deeper.
MAX_EXAMPLES = int(os.environ.get("RLHF_FUZZ_EXAMPLES", "15"))
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


def _document() -> dict:
    """The OpenAPI document, from an app that is built and never started."""
    with tempfile.TemporaryDirectory() as tmp:
        app = create_app(Settings(database_url=f"sqlite:///{tmp}/spec.sqlite3", media_dir=Path(tmp), secret_key="x"))
        document = app.openapi()
        app.state.db.dispose()
    return document


DOCUMENT = _document()
schema = schemathesis.openapi.from_dict(DOCUMENT)

# Who sends each operation's cases besides admin, who may call everything.
TRAINER = ("trainer",)
LABELERS = ("labeler", "teacher")
CALLERS: dict[str, tuple[str, ...]] = {
    "GET /healthz": (),
    "GET /media/{sha256}": (),  # signed URLs need no token
    "GET /api/v1/me": ("labeler", "trainer"),
    "POST /api/v1/session": (),  # the body carries the token to log in with
    "DELETE /api/v1/session": (),
    "POST /api/v1/annotators": (),
    "GET /api/v1/annotators": (),
    "POST /api/v1/annotators/{annotator_id}/revoke": (),
    "POST /api/v1/runs": TRAINER,
    "GET /api/v1/runs": TRAINER,
    "GET /api/v1/runs/{run_id}": TRAINER,
    "PATCH /api/v1/runs/{run_id}": TRAINER,
    "POST /api/v1/runs/{run_id}/metrics": TRAINER,
    "GET /api/v1/runs/{run_id}/metrics": TRAINER,
    "POST /api/v1/runs/{run_id}/batches": TRAINER,
    "GET /api/v1/runs/{run_id}/batches": TRAINER,
    "GET /api/v1/runs/{run_id}/labels": TRAINER,
    "GET /api/v1/runs/{run_id}/stats": TRAINER,
    "PUT /api/v1/runs/{run_id}/progress": TRAINER,
    "PUT /api/v1/runs/{run_id}/instructions": (),  # an admin's edit
    "GET /api/v1/runs/{run_id}/instructions": TRAINER,
    "GET /api/v1/runs/{run_id}/pace": TRAINER,
    "PUT /api/v1/runs/{run_id}/evaluations/{step}/video": TRAINER,
    "GET /api/v1/runs/{run_id}/evaluations": ("labeler", "trainer"),
    "GET /api/v1/runs/{run_id}/export": (),
    "GET /api/v1/batches/{batch_id}": TRAINER,
    "POST /api/v1/batches/{batch_id}/close": TRAINER,
    "GET /api/v1/queries/next": LABELERS,
    "GET /api/v1/queries/waiting": LABELERS,
    "POST /api/v1/queries/{query_id}/labels": LABELERS,
    "PUT /api/v1/queries/{query_id}/videos/{side}": TRAINER,
}
PUBLIC = {"GET /healthz", "GET /media/{sha256}", "POST /api/v1/session", "DELETE /api/v1/session"}  # no token needed
CLOSE = "/api/v1/batches/{batch_id}/close"
LABEL = "/api/v1/queries/{query_id}/labels"
UPLOAD = "/api/v1/queries/{query_id}/videos/{side}"


# --- the data the requests meet --------------------------------------------------------------


@dataclass
class World:
    api: Api
    ids: dict[str, list[int]] = field(default_factory=dict)  # existing rows, by path parameter
    aims: dict[tuple[str, str], list[int]] = field(default_factory=dict)  # for one operation's parameter
    keep: dict[str, set[int]] = field(default_factory=dict)  # rows the fuzzing must not spoil for later operations
    spare: dict[str, int] = field(default_factory=dict)  # what a request for a kept row goes to instead
    videos: list[str] = field(default_factory=list)  # signed URLs of stored videos
    statuses: Counter = field(default_factory=Counter)  # (operation, status code) of every response

    def token(self, role: str) -> str:
        return getattr(self.api, role)

    def ids_for(self, path: str, name: str) -> list[int]:
        return self.aims.get((path, name)) or self.ids[name]


CURRENT: dict[str, World] = {}  # the world of the database being fuzzed, for the hooks

# On one xdist worker, in order: `test_every_operation_succeeded_somewhere` reads what every
# fuzzed operation of its world answered, so the fuzzing of that world must have run beside it.
pytestmark = pytest.mark.xdist_group("fuzz")


def build_world(api: Api) -> World:
    client, trainer, admin = api.client, auth(api.trainer), auth(api.admin)
    other_trainer = make_token(api.database, "trainer", "trainer-2")
    annotator_ids = {
        token: client.get("/api/v1/me", headers=auth(token)).json()["id"]
        for token in (api.admin, api.trainer, api.labeler, api.teacher, other_trainer)
    }
    victims = [
        client.post("/api/v1/annotators", json={"name": f"victim-{role}", "role": role}, headers=admin).json()["id"]
        for role in ("labeler", "trainer", "teacher")
    ]

    run = api.create_run(config={"lr": 0.001})["id"]
    pair_run = api.create_run(labels_per_query=2, max_skips=1)["id"]
    finished = api.create_run(name="finished")["id"]
    patchable = api.create_run(name="patchable")["id"]
    assert client.patch(f"/api/v1/runs/{finished}", json={"status": "finished"}, headers=trainer).status_code == 200
    foreign_run = client.post(
        "/api/v1/runs", json={"env": "cheetah_run", "method": "pebble"}, headers=auth(other_trainer)
    ).json()["id"]
    segments = [{"start_step": 0, "length": 3}, {"start_step": 7, "length": 3}]

    ready = api.ready_batch(run, 6)
    pairs = api.ready_batch(pair_run, 2)
    pending = api.post_batch(run, 4)
    closable = api.ready_batch(pair_run, 2)
    closed = api.ready_batch(pair_run, 1)
    foreign = client.post(
        f"/api/v1/runs/{foreign_run}/batches", json={"queries": [{"segments": segments}]}, headers=auth(other_trainer)
    ).json()
    # a lease held by each caller (a label from them is taken), a label, an expired query
    held = [api.next(getattr(api, role), run_id=run).json()["id"] for role in ("admin", "labeler", "teacher")]
    labeled = api.next(api.labeler, run_id=pair_run).json()["id"]
    assert api.label(api.labeler, labeled, "left", response_ms=1200).status_code == 201
    held += [api.next(getattr(api, role), run_id=pair_run).json()["id"] for role in ("labeler", "teacher")]
    assert client.post(f"/api/v1/batches/{closed['id']}/close", headers=trainer).status_code == 200
    metrics = {"step": 10, "values": {"loss": 0.5, "accuracy": 0.9}}
    assert client.post(f"/api/v1/runs/{run}/metrics", json=metrics, headers=trainer).status_code == 201

    batches = [ready, pairs, pending, closable, closed, foreign]
    queries = {b["id"]: [q["id"] for q in b["queries"]] for b in batches}
    world = World(api)
    world.ids = {
        "run_id": [run, pair_run, finished, patchable, foreign_run],
        "batch_id": list(queries),
        "query_id": [q for qs in queries.values() for q in qs],
        "annotator_id": [*victims, annotator_ids[api.admin]],  # the admin's own: a 409
    }
    world.aims = {
        (CLOSE, "batch_id"): [closable["id"], closed["id"], foreign["id"]],
        (LABEL, "query_id"): [*held, labeled, *queries[closed["id"]], *queries[pending["id"]][:1]],
        (UPLOAD, "query_id"): [*queries[pending["id"]], *queries[ready["id"]][:1], *queries[foreign["id"]]],
    }
    world.keep = {
        "annotator_id": set(annotator_ids.values()) - {annotator_ids[api.admin]},  # the tokens the fuzzing uses
        "run_id": {run, pair_run},  # running, so that they take batches
        "batch_id": {ready["id"], pairs["id"], pending["id"]},  # open, for `next`, labels and uploads
    }
    world.videos = [url for q in ready["queries"] for url in q["videos"].values()]
    world.spare = {"annotator_id": victims[0], "run_id": patchable, "batch_id": closable["id"]}
    return world


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def world(request, tmp_path_factory) -> Iterator[World]:
    tmp = tmp_path_factory.mktemp(f"fuzz-{request.param}")
    url = fresh_database_url(request, request.param, tmp)
    database = Database(make_engine(url, pool_size=4))
    service = Settings(
        database_url=url, media_dir=tmp / "media", max_video_bytes=LIMIT, auth_cache_s=0, sqlite_synchronous="OFF"
    )
    try:
        with TestClient(create_app(service, database=database)) as client:
            CURRENT["world"] = build_world(Api(client, database))
            yield CURRENT["world"]
    finally:
        CURRENT.pop("world", None)
        database.dispose()


# --- generation: ids aimed at existing rows, tokens to log in with, video bodies --------------


ID_PARAMETERS = ("run_id", "batch_id", "query_id", "annotator_id")


def _existing(path: str, name: str) -> st.SearchStrategy[int]:
    """An id of an existing row, chosen when drawn (the world is built after collection)."""

    def pick(i: int) -> int:
        ids = CURRENT["world"].ids_for(path, name)
        return ids[i % len(ids)]

    return st.integers(min_value=0, max_value=255).map(pick)


def _aim(strategy: st.SearchStrategy, path: str, names: list[str]) -> st.SearchStrategy:
    """Half the time, the generated parameters with the named ones replaced by existing ids."""

    def replace(values):
        if not isinstance(values, dict):
            return st.just(values)
        return st.fixed_dictionaries(
            {**{k: st.just(v) for k, v in values.items()}, **{name: _existing(path, name) for name in names}}
        )

    return st.one_of(strategy, strategy.flatmap(replace))


@schema.hook
def before_generate_path_parameters(context, strategy):
    path = context.operation.path
    names = [name for name in ID_PARAMETERS if "{" + name + "}" in path]
    return _aim(strategy, path, names) if names else strategy


@schema.hook
def before_generate_query(context, strategy):
    path = context.operation.path
    return _aim(strategy, path, ["run_id"]) if path in ("/api/v1/queries/next", "/api/v1/queries/waiting") else strategy


@schema.hook
def before_generate_body(context, strategy):
    if context.operation.path != "/api/v1/session":
        return strategy
    roles = st.sampled_from(("admin", "trainer", "labeler", "teacher"))
    return st.one_of(strategy, roles.map(lambda role: {"token": CURRENT["world"].token(role)}))


MEDIA_VARIANTS = (None, "bytes=0-15", "bytes=8-", "bytes=-4", "bytes=100000-", "bytes=5-2", "lines=1-2", "forged")


@schema.hook
def flatmap_case(context, case):
    """Half the media requests use a real signed URL: as it is, with a Range header (206, 416 or
    400 for a malformed one), or with a forged signature (403)."""
    if context.operation.path != "/media/{sha256}":
        return st.just(case)

    def signed(choice: tuple[int, int]):
        videos = CURRENT["world"].videos
        path, _, query = videos[choice[0] % len(videos)].partition("?")
        variant = MEDIA_VARIANTS[choice[1] % len(MEDIA_VARIANTS)]
        case.path_parameters = {"sha256": path.rsplit("/", 1)[1]}
        case.query = dict(part.split("=", 1) for part in query.split("&"))
        if variant == "forged":
            case.query["sig"] = case.query["sig"][::-1]
        elif variant is not None:
            case.headers = {**(case.headers or {}), "Range": variant}
        return case

    return st.one_of(st.just(case), st.tuples(st.integers(0, 255), st.integers(0, 255)).map(signed))


def _video_bodies(head: bytes, other: bytes) -> st.SearchStrategy[bytes]:
    return st.one_of(
        st.binary(min_size=1, max_size=256).map(lambda junk: head + junk),  # a video of the declared type
        st.binary(min_size=1, max_size=256).map(lambda junk: other + junk),  # the other type: 415
        st.binary(max_size=64),  # not a video (415), or empty (422)
        st.just(head + bytes(LIMIT)),  # over the limit: 413
    )


schemathesis.openapi.media_type("video/mp4", _video_bodies(MP4_HEAD, WEBM_HEAD))
schemathesis.openapi.media_type("video/webm", _video_bodies(WEBM_HEAD, MP4_HEAD))


# Operations that spoil a row for later ones, and the path parameter that names it.
SPOILERS = {
    ("POST", "/api/v1/annotators/{annotator_id}/revoke"): "annotator_id",  # a token the fuzzing uses
    ("PATCH", "/api/v1/runs/{run_id}"): "run_id",  # a finished run takes no batches
    ("POST", CLOSE): "batch_id",  # closing expires the queries that `next` and labels need
}


def _spare_kept_rows(case, world: World) -> None:
    """Point a request that would spoil a row later operations need at a spare row instead."""
    name = SPOILERS.get((case.operation.method.upper(), case.operation.path))
    params = case.path_parameters or {}
    if name in params and _as_path_int(params[name]) in world.keep[name]:
        params[name] = world.spare[name]


def _as_path_int(value: object) -> int | None:
    """The id the service reads from a path segment: FastAPI takes '01', ' 1', '1.0' and 1.0 as 1."""
    if isinstance(value, bool):
        return None
    try:
        return _INT.validate_python(value if isinstance(value, str) else str(value))
    except ValidationError:
        return None


_INT = TypeAdapter(int)


# --- the tests -------------------------------------------------------------------------------


def test_every_operation_has_its_callers():
    operations = {f"{method.upper()} {path}" for path, item in DOCUMENT["paths"].items() for method in item}
    assert operations == set(CALLERS)


@schema.parametrize()
@settings(
    max_examples=MAX_EXAMPLES, derandomize=True, deadline=None, database=None, suppress_health_check=list(HealthCheck)
)
def test_fuzz(case, world):
    _spare_kept_rows(case, world)
    label = f"{case.operation.method.upper()} {case.operation.path}"
    # Generated cases go out as admin, as the operation's own callers and without a token; the
    # coverage phase's (boundary values, each kind of invalid input, unexpected methods) as admin
    # only: for those the caller makes no difference past the role check, and they are most cases.
    if case.meta is not None and case.meta.phase.name == "coverage":
        roles: tuple[str | None, ...] = ("admin",)
    else:
        roles = ("admin", *CALLERS[label], *(() if label in PUBLIC else (None,)))
    for role in roles:
        headers = auth(world.token(role)) if role else {}
        response = case.call_and_validate(headers=headers, checks=CHECKS, app=world.api.client.app)
        world.statuses[(label, response.status_code)] += 1
        if role is None:
            assert response.status_code in (401, 422), f"{label} without a token: {response.status_code}"


def test_every_operation_succeeded_somewhere(world):
    """The fuzzing got past validation and lookups: each operation answered some request with a 2xx."""
    fuzzed = {label for label, _ in world.statuses}
    if fuzzed != set(CALLERS):
        pytest.skip(f"only {len(fuzzed)} of {len(CALLERS)} operations were fuzzed on this database")
    succeeded = {label for label, status in world.statuses if 200 <= status < 300}
    assert succeeded == set(CALLERS), sorted(set(CALLERS) - succeeded)
