"""Request bodies other than videos are capped (`max_body_bytes`, 413) before they are parsed."""

from __future__ import annotations

import json

import httpx
import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.db import Database, make_engine
from server.repository import table_counts
from tests.server.conftest import Api, auth, fake_mp4, make_token, segments

LIMIT = 4096


def big_batch(num_queries: int) -> dict:
    return {
        "queries": [
            {"segments": [segments(100 * i), segments(100 * i + 50)], "selection": {"note": "x" * 200}}
            for i in range(num_queries)
        ]
    }


def in_chunks(data: bytes, size: int = 1000):
    for i in range(0, len(data), size):
        yield data[i : i + size]


@pytest.fixture
def small_api(settings, database) -> Api:
    app = create_app(settings.model_copy(update={"max_body_bytes": LIMIT}), database=database)
    with TestClient(app) as client:
        yield Api(client, database)


def test_a_declared_body_over_the_limit_is_413_and_stores_nothing(small_api):
    run = small_api.create_run()
    before = small_api.counts()
    body = json.dumps(big_batch(30)).encode()
    assert len(body) > LIMIT
    response = small_api.client.post(
        f"/api/v1/runs/{run['id']}/batches",
        content=body,
        headers={**auth(small_api.trainer), "Content-Type": "application/json"},
    )
    assert response.status_code == 413
    assert f"{len(body)} bytes exceeds the limit of {LIMIT} bytes" in response.json()["detail"]
    assert small_api.counts() == before


def test_a_chunked_body_is_held_to_the_limit(small_api):
    run = small_api.create_run()
    before = small_api.counts()
    url = f"/api/v1/runs/{run['id']}/batches"
    headers = {**auth(small_api.trainer), "Content-Type": "application/json"}
    over = small_api.client.post(url, content=in_chunks(json.dumps(big_batch(30)).encode()), headers=headers)
    assert over.status_code == 413
    assert f"exceeds the limit of {LIMIT} bytes" in over.json()["detail"]
    assert small_api.counts() == before
    under = small_api.client.post(url, content=in_chunks(json.dumps(big_batch(2)).encode(), 100), headers=headers)
    assert under.status_code == 201, under.text
    assert len(under.json()["queries"]) == 2


def test_videos_keep_their_own_larger_limit(small_api):
    run = small_api.create_run()
    query = small_api.post_batch(run["id"], 1)["queries"][0]
    video = fake_mp4("big", 3 * LIMIT)  # over the body limit, under max_video_bytes (64 KiB here)
    assert small_api.upload(query["id"], "left", video).status_code == 200


def test_a_real_server_refuses_an_oversized_chunked_body(service_process, monkeypatch):
    monkeypatch.setenv("RLHF_MAX_BODY_BYTES", str(LIMIT))
    service = service_process.start()
    database = Database(make_engine(service.database_url, pool_size=1))
    token = make_token(database, "trainer")
    with httpx.Client(base_url=service.url, headers=auth(token), timeout=10) as http:
        run = http.post("/api/v1/runs", json={"env": "walker_walk", "method": "duo"})
        assert run.status_code == 201, run.text
        url = f"/api/v1/runs/{run.json()['id']}/batches"
        json_type = {"Content-Type": "application/json"}
        over = http.post(url, content=in_chunks(json.dumps(big_batch(30)).encode()), headers=json_type)
        assert over.status_code == 413
        assert f"exceeds the limit of {LIMIT} bytes" in over.json()["detail"]
        under = http.post(url, content=in_chunks(json.dumps(big_batch(2)).encode(), 100), headers=json_type)
        assert under.status_code == 201, under.text
    with database.session(write=False) as session:
        assert table_counts(session)["queries"] == 2
    database.dispose()


def test_a_content_length_beside_chunked_framing_does_not_get_a_body_past_the_limit():
    """h11 frames a body with both headers as chunked; the declared length must not be trusted."""
    import asyncio

    from server.limits import BodyLimit

    reached, sent = [], []

    async def app(scope, receive, send):  # the service: must not be reached
        reached.append(scope["path"])

    chunks = [{"type": "http.request", "body": b"x" * 1000, "more_body": True} for _ in range(5)]
    chunks.append({"type": "http.request", "body": b"", "more_body": False})

    async def receive():
        return chunks.pop(0)

    async def send(message):
        sent.append(message)

    scope = {
        "type": "http",
        "method": "POST",
        "path": "/api/v1/runs",
        "root_path": "",
        "headers": [(b"content-length", b"10"), (b"transfer-encoding", b"chunked")],
    }
    asyncio.run(BodyLimit(app, LIMIT)(scope, receive, send))
    assert reached == [] and sent[0]["status"] == 413
    assert json.loads(sent[1]["body"])["detail"] == f"request body exceeds the limit of {LIMIT} bytes"
