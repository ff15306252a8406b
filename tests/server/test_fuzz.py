"""Schema-driven fuzzing: Schemathesis generates requests from the service's OpenAPI document.

Every /api/v1 operation gets generated path and query parameters and bodies, valid ones and
invalid ones (Schemathesis's positive and negative modes, plus its deterministic coverage
phase of boundary values), sent through the real app to a real database that holds data: runs,
batches with pending, ready, leased, labelled and expired queries. Path ids are aimed at those
rows part of the time (`aim_*` hooks below), so requests reach the code behind a 404.

Each case is sent as admin and as the role that owns the endpoint (trainer, or labeler and
teacher), and every response is checked: no 5xx, a status code the document lists, a
Content-Type it lists, and a body that matches the documented schema. The upload endpoint's
video/mp4 and video/webm bodies come from a strategy of our own (real headers, the other
format's header, junk, empty, one byte over the limit).

Generation is derandomised, so a run is repeatable; like the rest of the service suite it runs
on SQLite and on PostgreSQL.
"""

from __future__ import annotations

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
MAX_EXAMPLES = 12  # generated cases per operation and mode, on top of the coverage phase's
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


def _document() -> dict:
    """The OpenAPI document, from an app that is built and never started."""
    with tempfile.TemporaryDirectory() as tmp:
        app = create_app(Settings(database_url=f"sqlite:///{tmp}/spec.sqlite3", media_dir=Path(tmp), secret_key="x"))
        document = app.openapi()
        app.state.db.dispose()
    return document


DOCUMENT = _document()
schema = schemathesis.openapi.from_dict(DOCUMENT).include(path_regex="^/api/v1/")

# Who sends each operation's cases, besides admin (who may call everything).
ADMIN_ONLY: tuple[str, ...] = ()
TRAINER = ("trainer",)
LABELERS = ("labeler", "teacher")
CALLERS = {
    "GET /api/v1/me": ("labeler", "trainer"),
    "POST /api/v1/session": ADMIN_ONLY,  # no token needed: the body carries one
    "DELETE /api/v1/session": ADMIN_ONLY,
    "POST /api/v1/annotators": ADMIN_ONLY,
    "GET /api/v1/annotators": ADMIN_ONLY,
    "POST /api/v1/annotators/{annotator_id}/revoke": ADMIN_ONLY,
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
    "GET /api/v1/runs/{run_id}/export": ADMIN_ONLY,
    "GET /api/v1/batches/{batch_id}": TRAINER,
    "POST /api/v1/batches/{batch_id}/close": TRAINER,
    "GET /api/v1/queries/next": LABELERS,
    "GET /api/v1/queries/waiting": LABELERS,
    "POST /api/v1/queries/{query_id}/labels": LABELERS,
    "PUT /api/v1/queries/{query_id}/videos/{side}": TRAINER,
}


# --- the data the fuzzed requests meet -------------------------------------------------------


@dataclass
class World:
    api: Api
    ids: dict[str, list[int]] = field(default_factory=dict)
    admin_id: int = 0
    protected: set[int] = field(default_factory=set)  # annotators whose tokens the fuzzing uses
    statuses: Counter = field(default_factory=Counter)  # (operation, status) of every fuzzed response

    def token(self, role: str) -> str:
        return getattr(self.api, role)


CURRENT: dict[str, World] = {}  # the world of the database being fuzzed, for the hooks


def build_world(api: Api) -> World:
    client, trainer = api.client, auth(api.trainer)
    world = World(api)
    other_trainer = make_token(api.database, "trainer", "trainer-2")
    ids = {token: client.get("/api/v1/me", headers=auth(token)).json()["id"]
           for token in (api.admin, api.trainer, api.labeler, api.teacher, other_trainer)}
    world.admin_id = ids[api.admin]
    world.protected = set(ids.values()) - {world.admin_id}  # the admin may try to revoke itself: a 409
    victims = [
        client.post("/api/v1/annotators", json={"name": f"victim-{i}", "role": role}, headers=auth(api.admin)).json()["id"]
        for i, role in enumerate(("labeler", "trainer", "teacher"))
    ]

    run = api.create_run(config={"lr": 0.001})["id"]
    pair_run = api.create_run(labels_per_query=2, max_skips=1)["id"]
    finished = api.create_run(name="finished")["id"]
    assert client.patch(f"/api/v1/runs/{finished}", json={"status": "finished"}, headers=trainer).status_code == 200
    foreign = client.post("/api/v1/runs", json={"env": "cheetah_run", "method": "pebble"}, headers=auth(other_trainer))
    foreign_run = foreign.json()["id"]

    ready = api.ready_batch(run, 6)
    pairs = api.ready_batch(pair_run, 2)
    pending = api.post_batch(run, 4)
    to_close = api.ready_batch(pair_run, 1)
    foreign_batch = client.post(
        f"/api/v1/runs/{foreign_run}/batches",
        json={"queries": [{"segments": [{"start_step": 0, "length": 3}, {"start_step": 7, "length": 3}]}]},
        headers=auth(other_trainer),
    ).json()
    # leases held by each caller (so that a label for them is taken), a label, an expired query
    for role in ("admin", "labeler", "teacher"):
        assert api.next(world.token(role), run_id=run).status_code == 200
    labeled = api.next(api.labeler, run_id=pair_run).json()["id"]
    assert api.label(api.labeler, labeled, "left", response_ms=1200).status_code == 201
    assert api.next(api.labeler, run_id=pair_run).status_code == 200  # and hold the next one
    assert client.post(f"/api/v1/batches/{to_close['id']}/close", headers=trainer).status_code == 200
    post = client.post(f"/api/v1/runs/{run}/metrics", json={"step": 10, "values": {"loss": 0.5, "acc": 0.9}},
                       headers=trainer)
    assert post.status_code == 201

    batches = [ready, pairs, pending, to_close, foreign_batch]
    world.ids = {
        "run_id": [run, pair_run, finished, foreign_run],
        "batch_id": [b["id"] for b in batches],
        "query_id": [q["id"] for b in batches for q in b["queries"]],
        "annotator_id": [*victims, world.admin_id],
    }
    return world


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def world(request, tmp_path_factory) -> Iterator[World]:
    tmp = tmp_path_factory.mktemp(f"fuzz-{request.param}")
    url = fresh_database_url(request, request.param, tmp)
    database = Database(make_engine(url, pool_size=4))
    service = Settings(database_url=url, media_dir=tmp / "media", max_video_bytes=LIMIT, auth_cache_s=0,
                       sqlite_synchronous="OFF")
    try:
        with TestClient(create_app(service, database=database)) as client:
            CURRENT["world"] = build_world(Api(client, database))
            yield CURRENT["world"]
    finally:
        CURRENT.pop("world", None)
        database.dispose()


# --- generation: aim ids at existing rows, make video bodies --------------------------------


ID_PARAMETERS = ("run_id", "batch_id", "query_id", "annotator_id")


def _existing(kind: str) -> st.SearchStrategy[int]:
    """An id of an existing row (looked up when drawn: the world is built after collection)."""
    return st.integers(min_value=0, max_value=1000).map(lambda i: CURRENT["world"].ids[kind][i % len(CURRENT["world"].ids[kind])])


def _aimed(values: object, names: list[str]) -> st.SearchStrategy:
    if not isinstance(values, dict):
        return st.just(values)
    return st.fixed_dictionaries({**{k: st.just(v) for k, v in values.items()}, **{n: _existing(n) for n in names}})


@schema.hook
def before_generate_path_parameters(context, strategy):
    names = [n for n in ID_PARAMETERS if "{" + n + "}" in context.operation.path]
    if not names:
        return strategy
    return st.one_of(strategy, strategy.flatmap(lambda values: _aimed(values, names)))


@schema.hook
def before_generate_query(context, strategy):
    if context.operation.path not in ("/api/v1/queries/next", "/api/v1/queries/waiting"):
        return strategy

    def aim(values):
        if not isinstance(values, dict):
            return st.just(values)
        return st.fixed_dictionaries({**{k: st.just(v) for k, v in values.items()}, "run_id": _existing("run_id")})

    return st.one_of(strategy, strategy.flatmap(aim))


@schema.hook
def before_generate_body(context, strategy):
    if context.operation.path != "/api/v1/session":
        return strategy
    tokens = st.sampled_from(("admin", "trainer", "labeler", "teacher")).map(lambda r: {"token": CURRENT["world"].token(r)})
    return st.one_of(strategy, tokens)


def _video_bodies(head: bytes, other: bytes) -> st.SearchStrategy[bytes]:
    return st.one_of(
        st.binary(min_size=1, max_size=256).map(lambda b: head + b),  # a video of the declared type
        st.binary(min_size=1, max_size=256).map(lambda b: other + b),  # the other type's bytes: 415
        st.binary(max_size=64),  # not a video (415), or empty (422)
        st.just(head + bytes(LIMIT)),  # over the limit: 413
    )


schemathesis.openapi.media_type("video/mp4", _video_bodies(MP4_HEAD, WEBM_HEAD))
schemathesis.openapi.media_type("video/webm", _video_bodies(WEBM_HEAD, MP4_HEAD))


# --- the tests -------------------------------------------------------------------------------


def test_every_operation_has_callers():
    operations = {f"{method.upper()} {path}" for path, item in DOCUMENT["paths"].items() if path.startswith("/api/v1/")
                  for method in item}
    assert operations == set(CALLERS)


@schema.parametrize()
@settings(max_examples=MAX_EXAMPLES, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck))
def test_fuzz(case, world):
    if case.path_parameters and case.path_parameters.get("annotator_id") in world.protected:
        case.path_parameters["annotator_id"] = world.ids["annotator_id"][0]  # keep the tokens we fuzz with
    label = f"{case.method.upper()} {case.operation.path}"
    for role in ("admin", *CALLERS[label]):
        response = case.call_and_validate(headers=auth(world.token(role)), checks=CHECKS, app=world.api.client.app)
        world.statuses[(label, response.status_code)] += 1
