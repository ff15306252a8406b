"""The REST contract's behaviour on the happy paths, against both databases."""

from __future__ import annotations

import json
import time
from datetime import datetime, timedelta

import pytest

from server import leases, repository
from server.models import utcnow
from server.repository import canonical_outcome
from tests.server.conftest import WEBM_HEAD, auth, fake_mp4, segments


def test_healthz(client):
    assert client.get("/healthz").json() == {"status": "ok"}


def test_run_lifecycle_and_counts(api):
    run = api.create_run(name="walker duo 1", config={"seed": 3})
    assert run["status"] == "running" and run["config"] == {"seed": 3}
    assert (run["n_batches"], run["n_queries"], run["n_labeled"]) == (0, 0, 0)
    api.ready_batch(run["id"], 3)
    got = api.client.get(f"/api/v1/runs/{run['id']}", headers=auth(api.trainer)).json()
    assert (got["n_batches"], got["n_queries"], got["n_labeled"]) == (1, 3, 0)
    listed = api.client.get("/api/v1/runs", headers=auth(api.admin)).json()
    assert [r["id"] for r in listed] == [run["id"]]
    done = api.client.patch(f"/api/v1/runs/{run['id']}", json={"status": "finished"}, headers=auth(api.trainer))
    assert done.json()["status"] == "finished"


def test_trainer_sees_only_its_own_runs(api, database):
    from tests.server.conftest import make_token

    run = api.create_run()
    other = make_token(database, "trainer", "trainer-2")
    assert api.client.get("/api/v1/runs", headers=auth(other)).json() == []
    response = api.client.get(f"/api/v1/runs/{run['id']}", headers=auth(other))
    assert response.status_code == 403 and "another trainer" in response.json()["detail"]


def test_query_becomes_ready_with_both_videos(api):
    run = api.create_run()
    batch = api.post_batch(run["id"], 1)
    query_id = batch["queries"][0]["id"]
    assert batch["queries"][0]["status"] == "pending"
    assert api.next(api.labeler).status_code == 204
    assert api.upload(query_id, "left", fake_mp4("a")).json()["status"] == "pending"
    assert api.next(api.labeler).status_code == 204
    assert api.upload(query_id, "right", WEBM_HEAD + b"x" * 100, "video/webm").json()["status"] == "ready"
    leased = api.next(api.labeler)
    assert leased.status_code == 200 and leased.json()["id"] == query_id


def test_same_bytes_stored_once(api):
    run = api.create_run()
    batch = api.post_batch(run["id"], 2)
    data = fake_mp4("same")
    for query in batch["queries"]:
        assert api.upload(query["id"], "left", data).status_code == 200
    assert api.counts()["videos"] == 1
    files = [p for p in api.client.app.state.media.root.rglob("*.mp4")]
    assert len(files) == 1 and files[0].read_bytes() == data


def test_retried_upload_of_the_same_video_is_harmless(api):
    run = api.create_run()
    query_id = api.ready_batch(run["id"], 1)["queries"][0]["id"]
    again = api.upload(query_id, "left", fake_mp4(f"{query_id}-left"))
    assert again.status_code == 200 and again.json()["status"] == "ready"
    different = api.upload(query_id, "left", fake_mp4("other"))
    assert different.status_code == 409


def test_true_rewards_only_for_teacher_and_admin(api):
    run = api.create_run()
    api.ready_batch(run["id"], 2)
    teacher_view = api.next(api.teacher).json()
    labeler_view = api.next(api.labeler).json()
    assert all(len(s["true_rewards"]) == s["length"] for s in teacher_view["segments"])
    assert all(s["true_rewards"] is None for s in labeler_view["segments"])
    batch_id = teacher_view["batch_id"]
    trainer_batch = api.client.get(f"/api/v1/batches/{batch_id}", headers=auth(api.trainer)).json()
    admin_batch = api.client.get(f"/api/v1/batches/{batch_id}", headers=auth(api.admin)).json()
    assert all(s["true_rewards"] is None for q in trainer_batch["queries"] for s in q["segments"])
    assert all(s["true_rewards"] is not None for q in admin_batch["queries"] for s in q["segments"])
    assert "selection" not in labeler_view and admin_batch["queries"][0]["selection"] == {"interval": 0.0}


def test_video_metadata_for_all_and_reference_reward_for_teachers(api):
    run = api.create_run()
    query = {
        "segments": [segments(0, 5, [1.0] * 5), segments(10, 5, [0.0] * 5)],
        "video": {"width": 224, "height": 224, "fps": 30, "frames": 5},
        "reference_step_reward": 0.42,
    }
    batch = api.client.post(
        f"/api/v1/runs/{run['id']}/batches", json={"queries": [query, query]}, headers=auth(api.trainer)
    ).json()
    for q in batch["queries"]:
        for side in ("left", "right"):
            assert api.upload(q["id"], side, fake_mp4(f"{q['id']}{side}")).status_code == 200
    teacher_view, labeler_view = api.next(api.teacher).json(), api.next(api.labeler).json()
    assert teacher_view["video"] == labeler_view["video"] == {"width": 224, "height": 224, "fps": 30.0, "frames": 5}
    assert teacher_view["reference_step_reward"] == 0.42 and labeler_view["reference_step_reward"] is None
    bad = {**query, "video": {"width": 224, "height": 224, "fps": 0, "frames": 5}}
    response = api.client.post(f"/api/v1/runs/{run['id']}/batches", json={"queries": [bad]}, headers=auth(api.trainer))
    assert response.status_code == 422 and "fps" in response.text


def test_canonical_outcome_table():
    assert canonical_outcome("left", False) == "first"
    assert canonical_outcome("right", False) == "second"
    assert canonical_outcome("left", True) == "second"
    assert canonical_outcome("right", True) == "first"
    assert canonical_outcome("equal", True) == "equal"
    assert canonical_outcome("skip", False) == "skip"


def test_display_order_and_outcome_follow_the_swap(api):
    """Over many assignments both orders occur, and `outcome` always names the posted segment."""
    run = api.create_run()
    batch = api.ready_batch(run["id"], 40)
    posted = {q["id"]: q for q in batch["queries"]}
    swaps = 0
    for _ in range(40):
        shown = api.next(api.teacher).json()
        first_start = posted[shown["id"]]["segments"][0]["start_step"]
        swapped = shown["segments"][0]["start_step"] != first_start
        swaps += swapped
        # the shown-left video is the posted-right one exactly when swapped
        left_video = shown["videos"]["left"].split("?")[0]
        assert (left_video == posted[shown["id"]]["videos"]["right"].split("?")[0]) == swapped
        label = api.label(api.teacher, shown["id"], "left", response_ms=1200).json()
        assert label["choice"] == "left" and label["swapped"] == swapped
        assert label["outcome"] == ("second" if swapped else "first")
        assert label["source"] == "scripted" and label["response_ms"] == 1200
    assert 5 <= swaps <= 35  # a fair coin over 40 tosses: fails with probability ~1e-6


def test_next_returns_the_held_query_again(api):
    run = api.create_run()
    api.ready_batch(run["id"], 3)
    first = api.next(api.labeler).json()
    again = api.next(api.labeler).json()
    assert again["id"] == first["id"] and again["assignment_id"] == first["assignment_id"]
    assert again["segments"] == first["segments"]
    other = api.next(api.teacher).json()
    assert other["id"] != first["id"]


class Clock:
    """The service's clock (`repository.utcnow`, and `leases.utcnow` for next and label), moved only
    by the test: a lease's expiry then does not depend on how fast a starved machine runs the
    requests in between."""

    def __init__(self) -> None:
        self.now = utcnow()

    def __call__(self) -> datetime:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += timedelta(seconds=seconds)


@pytest.fixture
def clock(monkeypatch) -> Clock:
    clock = Clock()
    monkeypatch.setattr(repository, "utcnow", clock)
    monkeypatch.setattr(leases, "utcnow", clock)
    return clock


def test_lease_expiry_returns_query_to_pool(api, settings, clock):
    settings.lease_s = 30
    run = api.create_run()
    query_id = api.ready_batch(run["id"], 1)["queries"][0]["id"]
    assert api.next(api.labeler).json()["id"] == query_id
    clock.advance(29)
    assert api.next(api.teacher).status_code == 204  # still held by the labeler
    clock.advance(2)
    assert api.next(api.teacher).json()["id"] == query_id  # lease ran out
    late = api.label(api.labeler, query_id, "left")
    assert late.status_code == 409 and "someone else" in late.json()["detail"]
    assert api.label(api.teacher, query_id, "right").status_code == 201


def test_late_label_accepted_when_nobody_else_took_it(api, settings, clock):
    settings.lease_s = 30
    run = api.create_run()
    query_id = api.ready_batch(run["id"], 1)["queries"][0]["id"]
    api.next(api.labeler)
    clock.advance(31)
    assert api.label(api.labeler, query_id, "equal").status_code == 201


def test_a_lease_taken_anew_shows_the_pair_the_same_way_round(api, settings):
    """A page still open on the expired lease answers in the order it shows; so does the new one."""
    settings.lease_s = 0.05
    run = api.create_run()
    queries = api.ready_batch(run["id"], 20)["queries"]
    first_start = {q["id"]: q["segments"][0]["start_step"] for q in queries}
    swapped = 0
    for _ in queries:
        shown = api.next(api.labeler).json()
        time.sleep(0.08)  # the lease lapses; nobody else took it, so the same query comes back
        again = api.next(api.labeler).json()
        assert again["id"] == shown["id"] and again["segments"] == shown["segments"]
        swapped += shown["segments"][0]["start_step"] != first_start[shown["id"]]
        assert api.label(api.labeler, shown["id"], "left").status_code == 201
    assert 0 < swapped < len(queries)  # both orders occur, so the check above means something


def test_finishing_a_run_closes_its_open_batches(api):
    run = api.create_run()
    labelled, waiting = api.ready_batch(run["id"], 2)["queries"]
    assert api.next(api.labeler).json()["id"] == labelled["id"]
    assert api.label(api.labeler, labelled["id"], "left").status_code == 201
    done = api.client.patch(f"/api/v1/runs/{run['id']}", json={"status": "finished"}, headers=auth(api.trainer))
    assert done.status_code == 200 and done.json()["status"] == "finished"
    (batch,) = api.client.get(f"/api/v1/runs/{run['id']}/batches", headers=auth(api.admin)).json()
    assert batch["status"] == "closed"
    statuses = {
        q["id"]: q["status"]
        for q in api.client.get(f"/api/v1/batches/{batch['id']}", headers=auth(api.admin)).json()["queries"]
    }
    assert statuses == {labelled["id"]: "labeled", waiting["id"]: "expired"}
    assert api.next(api.teacher).status_code == 204  # nothing of a finished run is handed out


def test_repeat_label_is_409_and_changes_nothing(api):
    run = api.create_run()
    query_id = api.ready_batch(run["id"], 1)["queries"][0]["id"]
    api.next(api.labeler)
    assert api.label(api.labeler, query_id, "left").status_code == 201
    before = api.counts()
    repeat = api.label(api.labeler, query_id, "right")
    assert repeat.status_code == 409 and "already labeled" in repeat.json()["detail"]
    assert api.counts() == before


def test_skip_goes_back_to_pool_until_the_limit(api, database):
    from tests.server.conftest import make_token

    run = api.create_run(max_skips=2)
    batch = api.ready_batch(run["id"], 1)
    query_id = batch["queries"][0]["id"]
    a, b, c = (make_token(database, "labeler", n) for n in ("a", "b", "c"))
    assert api.next(a).json()["id"] == query_id
    assert api.label(a, query_id, "skip").json()["outcome"] == "skip"
    assert api.next(a).status_code == 204  # a skipped it: not offered to a again
    assert api.next(b).json()["id"] == query_id
    api.label(b, query_id, "skip")
    assert api.next(c).status_code == 204  # two skips: final
    batch = api.client.get(f"/api/v1/batches/{batch['id']}", headers=auth(api.admin))
    assert batch.json()["status"] == "complete"
    assert batch.json()["queries"][0]["status"] == "labeled" and batch.json()["queries"][0]["n_skips"] == 2


def test_queries_skipped_by_everyone_are_counted_apart(api, database):
    from tests.server.conftest import make_token

    run = api.create_run(max_skips=2)
    batch = api.ready_batch(run["id"], 2)
    skipped, answered = (q["id"] for q in batch["queries"])
    a, b = (make_token(database, "labeler", n) for n in ("a", "b"))
    for who in (a, b):
        assert api.next(who).json()["id"] == skipped
        api.label(who, skipped, "skip")
    assert api.next(a).json()["id"] == answered
    api.label(a, answered, "left")
    got = api.client.get(f"/api/v1/batches/{batch['id']}", headers=auth(api.admin)).json()
    assert (got["status"], got["n_labeled"], got["n_skipped_out"]) == ("complete", 2, 1)
    listed = api.client.get(f"/api/v1/runs/{run['id']}/batches", headers=auth(api.trainer)).json()
    assert [(b["n_labeled"], b["n_skipped_out"]) for b in listed] == [(2, 1)]
    for path in (f"/api/v1/runs/{run['id']}", "/api/v1/runs"):
        body = api.client.get(path, headers=auth(api.admin)).json()
        row = body if isinstance(body, dict) else next(r for r in body if r["id"] == run["id"])
        assert (row["n_queries"], row["n_labeled"], row["n_skipped_out"], row["n_labels"]) == (2, 2, 1, 3)
    # with two answers wanted, one real answer and then skips: final, but not skipped by all
    pairs = api.create_run(labels_per_query=2, max_skips=1)
    batch = api.ready_batch(pairs["id"], 1)
    query_id = batch["queries"][0]["id"]
    assert api.next(a, run_id=pairs["id"]).json()["id"] == query_id
    api.label(a, query_id, "right")
    assert api.next(b, run_id=pairs["id"]).json()["id"] == query_id
    api.label(b, query_id, "skip")
    got = api.client.get(f"/api/v1/batches/{batch['id']}", headers=auth(api.admin)).json()
    assert (got["status"], got["n_labeled"], got["n_skipped_out"]) == ("complete", 1, 0)
    row = api.client.get(f"/api/v1/runs/{pairs['id']}", headers=auth(api.admin)).json()
    assert (row["n_labeled"], row["n_skipped_out"]) == (1, 0)


def test_several_labels_per_query(api, database):
    from tests.server.conftest import make_token

    run = api.create_run(labels_per_query=2)
    batch = api.ready_batch(run["id"], 1)
    query_id = batch["queries"][0]["id"]
    a, b, c = (make_token(database, "labeler", n) for n in ("a", "b", "c"))
    assert api.next(a).json()["id"] == query_id
    assert api.next(b).json()["id"] == query_id  # room for a second annotator
    assert api.next(c).status_code == 204  # both places leased
    assert api.label(a, query_id, "left").status_code == 201
    assert api.next(c).status_code == 204  # one label, one live lease: full
    assert api.label(b, query_id, "right").status_code == 201
    query = api.client.get(f"/api/v1/batches/{batch['id']}", headers=auth(api.admin)).json()["queries"][0]
    assert query["status"] == "labeled" and query["n_labels"] == 2 and len(query["labels"]) == 2


def test_a_label_frees_its_own_place(api, database):
    """The query's capacity after a label counts the other live leases, not the labeller's own
    (on PostgreSQL one statement finishes the lease and counts them, in one snapshot)."""
    from tests.server.conftest import make_token

    run = api.create_run(labels_per_query=2)
    batch = api.ready_batch(run["id"], 1)
    query_id = batch["queries"][0]["id"]
    a, b, c = (make_token(database, "labeler", n) for n in ("a", "b", "c"))
    assert api.next(a).json()["id"] == query_id
    assert api.label(a, query_id, "left").status_code == 201
    query = api.client.get(f"/api/v1/batches/{batch['id']}", headers=auth(api.admin)).json()["queries"][0]
    assert (query["status"], query["n_labels"]) == ("ready", 1)  # one label and no lease: one place open
    assert api.next(b).json()["id"] == query_id
    assert api.next(c).status_code == 204  # one label and b's lease: full


def test_label_feed_cursor(api):
    run = api.create_run()
    batch = api.ready_batch(run["id"], 5)
    for _ in range(5):
        query = api.next(api.teacher).json()
        assert api.label(api.teacher, query["id"], "left").status_code == 201
    feed = api.client.get(f"/api/v1/runs/{run['id']}/labels", params={"limit": 3}, headers=auth(api.trainer)).json()
    assert len(feed["labels"]) == 3 and feed["next_after"] == feed["labels"][-1]["id"]
    rest = api.client.get(
        f"/api/v1/runs/{run['id']}/labels", params={"after": feed["next_after"]}, headers=auth(api.trainer)
    ).json()
    ids = [x["id"] for x in feed["labels"] + rest["labels"]]
    assert ids == sorted(ids) and len(set(ids)) == 5
    assert {x["query_id"] for x in feed["labels"] + rest["labels"]} == {q["id"] for q in batch["queries"]}
    empty = api.client.get(
        f"/api/v1/runs/{run['id']}/labels", params={"after": rest["next_after"]}, headers=auth(api.trainer)
    ).json()
    assert empty == {"labels": [], "next_after": rest["next_after"]}
    status = api.client.get(f"/api/v1/batches/{batch['id']}", headers=auth(api.trainer)).json()
    assert status["status"] == "complete" and status["n_labeled"] == 5


def test_batch_idempotency_key(api):
    run = api.create_run()
    first = api.post_batch(run["id"], 2, idempotency_key="session-7")
    counts = api.counts()
    again = api.client.post(
        f"/api/v1/runs/{run['id']}/batches",
        json={"queries": [{"segments": [{"start_step": 0, "length": 5}, {"start_step": 9, "length": 5}]}] * 2},
        headers={**auth(api.trainer), "Idempotency-Key": "session-7"},
    )
    assert again.status_code == 200 and again.json()["id"] == first["id"]
    assert api.counts() == counts


def test_batch_indices_and_close(api):
    run = api.create_run()
    b0 = api.ready_batch(run["id"], 2)
    b1 = api.ready_batch(run["id"], 1)
    assert (b0["index"], b1["index"]) == (0, 1)
    query = api.next(api.teacher).json()
    api.label(api.teacher, query["id"], "right")
    closed = api.client.post(f"/api/v1/batches/{b0['id']}/close", headers=auth(api.trainer)).json()
    assert closed["status"] == "closed"
    assert sorted(q["status"] for q in closed["queries"]) == ["expired", "labeled"]
    assert api.next(api.teacher).json()["batch_id"] == b1["id"]
    listed = api.client.get(f"/api/v1/runs/{run['id']}/batches", headers=auth(api.trainer)).json()
    assert [(b["index"], b["n_queries"], b["n_labeled"]) for b in listed] == [(0, 2, 1), (1, 1, 0)]


def test_next_filters_by_run(api):
    run_a, run_b = api.create_run(), api.create_run()
    api.ready_batch(run_a["id"], 1)
    query_b = api.ready_batch(run_b["id"], 1)["queries"][0]
    assert api.next(api.labeler, run_id=run_b["id"]).json()["id"] == query_b["id"]


def test_metrics_roundtrip(api):
    run = api.create_run()
    for step, ret in ((1000, 10.5), (2000, 30.25)):
        response = api.client.post(
            f"/api/v1/runs/{run['id']}/metrics",
            json={"step": step, "values": {"eval/return": ret, "reward/accuracy": 0.5}},
            headers=auth(api.trainer),
        )
        assert response.status_code == 201 and response.json() == {"stored": 2}
    points = api.client.get(
        f"/api/v1/runs/{run['id']}/metrics", params={"name": "eval/return"}, headers=auth(api.admin)
    ).json()
    assert [(p["step"], p["value"]) for p in points] == [(1000, 10.5), (2000, 30.25)]


def test_export_jsonl(api):
    run = api.create_run()
    api.ready_batch(run["id"], 3)
    query = api.next(api.teacher).json()
    api.label(api.teacher, query["id"], "equal")
    response = api.client.get(f"/api/v1/runs/{run['id']}/export", headers=auth(api.admin))
    assert response.status_code == 200 and response.headers["content-type"].startswith("application/x-ndjson")
    lines = [json.loads(line) for line in response.text.splitlines()]
    assert lines[0]["type"] == "run" and lines[0]["id"] == run["id"]
    queries = lines[1:]
    assert len(queries) == 3 and all(len(q["videos"]["first"]) == 64 for q in queries)
    labeled = [q for q in queries if q["labels"]]
    assert len(labeled) == 1 and labeled[0]["labels"][0]["outcome"] == "equal"
    assert all(q["segments"][0]["true_rewards"] == [1.0] * 5 for q in queries)


def test_video_served_with_range(api):
    run = api.create_run()
    api.ready_batch(run["id"], 1)
    url = api.next(api.labeler).json()["videos"]["left"]
    whole = api.client.get(url)
    assert whole.status_code == 200 and whole.headers["content-type"] == "video/mp4"
    assert whole.headers["accept-ranges"] == "bytes"
    part = api.client.get(url, headers={"Range": "bytes=4-11"})
    assert part.status_code == 206 and part.content == b"ftypisom"
    assert part.headers["content-range"] == f"bytes 4-11/{len(whole.content)}"
    forged = url.replace("sig=", "sig=0")
    assert api.client.get(forged).status_code == 403


def test_annotator_tokens_and_revocation(api):
    made = api.client.post("/api/v1/annotators", json={"name": "bob", "role": "labeler"}, headers=auth(api.admin))
    assert made.status_code == 201
    token = made.json()["token"]
    assert api.client.get("/api/v1/me", headers=auth(token)).json()["name"] == "bob"
    names = [a["name"] for a in api.client.get("/api/v1/annotators", headers=auth(api.admin)).json()]
    assert "bob" in names and all(
        "token" not in a for a in api.client.get("/api/v1/annotators", headers=auth(api.admin)).json()
    )
    revoked = api.client.post(f"/api/v1/annotators/{made.json()['id']}/revoke", headers=auth(api.admin))
    assert revoked.status_code == 200 and revoked.json()["revoked_at"] is not None
    assert api.client.get("/api/v1/me", headers=auth(token)).status_code == 401


def test_tokens_are_stored_hashed(api):
    from sqlalchemy import select

    from server.auth import hash_token
    from server.models import Annotator

    with api.database.session(write=False) as session:
        stored = set(session.scalars(select(Annotator.token_hash)))
    assert api.labeler not in stored and hash_token(api.labeler) in stored
