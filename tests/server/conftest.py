"""The service through its real app (FastAPI's TestClient) over a real database."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from server import repository
from server.app import create_app
from server.db import Database
from server.repository import table_counts
from server.settings import Settings

MP4_HEAD = b"\x00\x00\x00\x20ftypisom\x00\x00\x02\x00isomiso2avc1mp41"
WEBM_HEAD = b"\x1a\x45\xdf\xa3\x9f\x42\x86\x81\x01"


def fake_mp4(tag: str, size: int = 2048) -> bytes:
    """Bytes that start like an MP4 file (the service checks the header, not the codec)."""
    body = (tag.encode() * (size // max(1, len(tag)) + 1))[: max(0, size - len(MP4_HEAD))]
    return MP4_HEAD + body


def make_token(database: Database, role: str, name: str | None = None) -> str:
    with database.session(write=True) as session:
        _, token = repository.create_annotator(session, name or role, role)
        session.commit()
    return token


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def segments(start: int, length: int = 5, rewards: list[float] | None = None) -> dict:
    seg = {"start_step": start, "length": length}
    if rewards is not None:
        seg["true_rewards"] = rewards
    return seg


class Api:
    """A few steps that most tests need, over the real HTTP interface."""

    def __init__(self, client: TestClient, database: Database) -> None:
        self.client = client
        self.database = database
        self.admin = make_token(database, "admin", "root")
        self.trainer = make_token(database, "trainer", "trainer-1")
        self.labeler = make_token(database, "labeler", "alice")
        self.teacher = make_token(database, "teacher", "oracle")

    def counts(self) -> dict[str, int]:
        with self.database.session(write=False) as session:
            return table_counts(session)

    def create_run(self, **body) -> dict:
        body = {"env": "walker_walk", "method": "duo", **body}
        response = self.client.post("/api/v1/runs", json=body, headers=auth(self.trainer))
        assert response.status_code == 201, response.text
        return response.json()

    def post_batch(self, run_id: int, num_queries: int, length: int = 5, idempotency_key: str | None = None) -> dict:
        queries = [
            {
                "segments": [
                    segments(100 * i, length, [1.0] * length),
                    segments(100 * i + 50, length, [0.0] * length),
                ],
                "selection": {"interval": 0.1 * i},
            }
            for i in range(num_queries)
        ]
        headers = auth(self.trainer) | ({"Idempotency-Key": idempotency_key} if idempotency_key else {})
        response = self.client.post(f"/api/v1/runs/{run_id}/batches", json={"queries": queries}, headers=headers)
        assert response.status_code in (200, 201), response.text
        return response.json()

    def upload(self, query_id: int, side: str, data: bytes, content_type: str = "video/mp4"):
        return self.client.put(
            f"/api/v1/queries/{query_id}/videos/{side}",
            content=data,
            headers={**auth(self.trainer), "Content-Type": content_type},
        )

    def ready_batch(self, run_id: int, num_queries: int) -> dict:
        batch = self.post_batch(run_id, num_queries)
        for query in batch["queries"]:
            for side in ("left", "right"):
                response = self.upload(query["id"], side, fake_mp4(f"{query['id']}-{side}"))
                assert response.status_code == 200, response.text
        return self.client.get(f"/api/v1/batches/{batch['id']}", headers=auth(self.trainer)).json()

    def next(self, token: str, **params):
        return self.client.get("/api/v1/queries/next", params=params, headers=auth(token))

    def label(self, token: str, query_id: int, choice: str, **extra):
        return self.client.post(
            f"/api/v1/queries/{query_id}/labels", json={"choice": choice, **extra}, headers=auth(token)
        )


@pytest.fixture
def settings(database_url, tmp_path) -> Settings:
    return Settings(database_url=database_url, media_dir=tmp_path / "media", max_video_bytes=64 * 1024, auth_cache_s=0)


@pytest.fixture
def app(settings, database):
    return create_app(settings, database=database)


@pytest.fixture
def client(app) -> Iterator[TestClient]:
    with TestClient(app) as test_client:
        yield test_client


@pytest.fixture
def api(client, database) -> Api:
    return Api(client, database)


def seed_ready_queries(http, trainer_token: str, num_queries: int, length: int = 10) -> tuple[int, list[int]]:
    """Over real HTTP (an httpx.Client on a running service): a run with `num_queries` ready queries."""
    headers = auth(trainer_token)
    run = http.post("/api/v1/runs", json={"env": "walker_walk", "method": "uniform"}, headers=headers)
    run.raise_for_status()
    run_id = run.json()["id"]
    queries = [
        {"segments": [segments(i, length, [float(i % 3)] * length), segments(i + 1, length, [1.0] * length)]}
        for i in range(num_queries)
    ]
    batch = http.post(f"/api/v1/runs/{run_id}/batches", json={"queries": queries}, headers=headers)
    batch.raise_for_status()
    query_ids = [q["id"] for q in batch.json()["queries"]]
    video = fake_mp4("shared")
    for query_id in query_ids:
        for side in ("left", "right"):
            put = http.put(
                f"/api/v1/queries/{query_id}/videos/{side}",
                content=video,
                headers={**headers, "Content-Type": "video/mp4"},
            )
            put.raise_for_status()
    return run_id, query_ids


def read_feed(http, trainer_token: str, run_id: int) -> list[dict]:
    labels, after = [], 0
    while True:
        page = http.get(f"/api/v1/runs/{run_id}/labels", params={"after": after}, headers=auth(trainer_token))
        page.raise_for_status()
        body = page.json()
        if not body["labels"]:
            return labels
        labels += body["labels"]
        after = body["next_after"]
