"""Policy videos: PUT /runs/{id}/evaluations/{step}/video and GET /runs/{id}/evaluations."""

from __future__ import annotations

from datetime import timedelta

import pytest

from server import repository
from server.media import MediaStore
from server.models import utcnow

from .conftest import auth, fake_mp4, make_token

pytestmark = pytest.mark.parametrize("database_url", ["sqlite", "postgresql"], indirect=True)


def put(
    api,
    run_id: int,
    step: int,
    data: bytes,
    queries: int = 0,
    labels: int = 0,
    token: str | None = None,
    content_type: str = "video/mp4",
):
    return api.client.put(
        f"/api/v1/runs/{run_id}/evaluations/{step}/video",
        params={"queries": queries, "labels": labels},
        content=data,
        headers={**auth(token or api.trainer), "Content-Type": content_type},
    )


def test_evaluations_are_listed_latest_first_with_playable_videos(api, database):
    run = api.create_run()
    for step, queries in ((0, 0), (5000, 20), (10000, 40)):
        response = put(api, run["id"], step, fake_mp4(f"policy-{step}"), queries, queries)
        assert response.status_code == 200, response.text
        assert (response.json()["step"], response.json()["queries"]) == (step, queries)
    listed = api.client.get(f"/api/v1/runs/{run['id']}/evaluations", headers=auth(api.trainer)).json()
    assert [e["step"] for e in listed] == [10000, 5000, 0] and [e["queries"] for e in listed] == [40, 20, 0]
    video = api.client.get(listed[1]["video"])
    assert video.status_code == 200 and video.content == fake_mp4("policy-5000")
    # a labeler (the person teaching) may watch them too
    labeler = make_token(database, "labeler")
    assert len(api.client.get(f"/api/v1/runs/{run['id']}/evaluations", headers=auth(labeler)).json()) == 3


def test_the_same_step_again_replaces_its_video(api):
    run = api.create_run()
    assert put(api, run["id"], 1000, fake_mp4("first"), 5, 5).status_code == 200
    again = put(api, run["id"], 1000, fake_mp4("second"), 6, 6)
    assert again.status_code == 200
    listed = api.client.get(f"/api/v1/runs/{run['id']}/evaluations", headers=auth(api.trainer)).json()
    assert len(listed) == 1 and listed[0]["queries"] == 6
    assert api.client.get(listed[0]["video"]).content == fake_mp4("second")


def test_bad_uploads_are_refused_and_change_nothing(api, database):
    run = api.create_run()
    other = make_token(database, "trainer", "someone-else")
    assert put(api, run["id"], 0, b"not a video").status_code == 415
    assert put(api, run["id"], 0, b"").status_code == 422
    assert put(api, run["id"], -1, fake_mp4("x")).status_code == 422
    assert put(api, run["id"], 0, fake_mp4("x"), token=other).status_code == 403
    assert put(api, 999_999, 0, fake_mp4("x")).status_code == 404
    assert put(api, run["id"], 0, fake_mp4("x") * 40).status_code == 413  # over max_video_bytes (64 KiB here)
    missing = api.client.put(
        f"/api/v1/runs/{run['id']}/evaluations/0/video",
        content=fake_mp4("x"),
        headers={**auth(api.trainer), "Content-Type": "video/mp4"},
    )
    assert missing.status_code == 422  # queries and labels are required
    assert api.client.get(f"/api/v1/runs/{run['id']}/evaluations", headers=auth(api.trainer)).json() == []
    assert (
        api.client.patch(
            f"/api/v1/runs/{run['id']}", json={"status": "finished"}, headers=auth(api.trainer)
        ).status_code
        == 200
    )
    finished = put(api, run["id"], 0, fake_mp4("late"))
    assert finished.status_code == 409 and "finished" in finished.json()["detail"]


def test_media_prune_keeps_policy_videos(api, database, settings):
    run = api.create_run()
    assert put(api, run["id"], 0, fake_mp4("kept")).status_code == 200
    store = MediaStore(settings.media_dir, settings.secret_key)
    with database.session(write=True) as session:
        removed, _ = repository.prune_videos(session, store, utcnow() + timedelta(days=1))
        session.commit()
    assert removed == 0
    listed = api.client.get(f"/api/v1/runs/{run['id']}/evaluations", headers=auth(api.trainer)).json()
    assert api.client.get(listed[0]["video"]).status_code == 200


def test_a_run_with_no_task_reward_takes_no_true_rewards(api):
    run = api.client.post(
        "/api/v1/runs", json={"env": "quadruped_walk", "method": "duo", "task_reward": False}, headers=auth(api.trainer)
    ).json()
    assert run["task_reward"] is False
    pair = {"segments": [{"start_step": 0, "length": 5, "true_rewards": [1.0] * 5}, {"start_step": 50, "length": 5}]}
    for query in (
        pair,
        {"segments": [{"start_step": 0, "length": 5}, {"start_step": 50, "length": 5}], "reference_step_reward": 0.3},
    ):
        refused = api.client.post(
            f"/api/v1/runs/{run['id']}/batches", json={"queries": [query]}, headers=auth(api.trainer)
        )
        assert refused.status_code == 422 and "no task reward" in refused.json()["detail"]
    assert api.client.get(f"/api/v1/runs/{run['id']}/batches", headers=auth(api.trainer)).json() == []
    plain = {"segments": [{"start_step": 0, "length": 5}, {"start_step": 50, "length": 5}]}
    assert (
        api.client.post(
            f"/api/v1/runs/{run['id']}/batches", json={"queries": [plain]}, headers=auth(api.trainer)
        ).status_code
        == 201
    )
