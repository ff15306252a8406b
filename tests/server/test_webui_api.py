"""The API the web UI needs: session login, the waiting count, `exclude`, and run statistics."""

from __future__ import annotations

from tests.server.conftest import auth, fake_mp4, segments


def test_log_in_sets_a_session_cookie_that_acts_for_the_token(api):
    bad = api.client.post("/api/v1/session", json={"token": "rlhf_wrong"})
    assert bad.status_code == 401 and "not valid" in bad.json()["detail"] and "rlhf_session" not in bad.cookies
    response = api.client.post("/api/v1/session", json={"token": api.labeler})
    assert response.status_code == 200 and response.json()["role"] == "labeler"
    set_cookie = response.headers["set-cookie"].lower()
    assert "httponly" in set_cookie and "samesite=strict" in set_cookie
    me = api.client.get("/api/v1/me")  # no Authorization header: the cookie
    assert me.status_code == 200 and me.json()["name"] == "alice"
    assert api.client.get("/api/v1/runs").status_code == 403  # a labeler's session is a labeler
    assert api.client.delete("/api/v1/session").status_code == 204
    api.client.cookies.clear()
    assert api.client.get("/api/v1/me").status_code == 401


def test_a_revoked_annotators_session_stops_working(api):
    api.client.post("/api/v1/session", json={"token": api.labeler})
    me = api.client.get("/api/v1/me").json()
    cookie = api.client.cookies.get("rlhf_session")
    api.client.cookies.clear()
    assert api.client.post(f"/api/v1/annotators/{me['id']}/revoke", headers=auth(api.admin)).status_code == 200
    api.client.cookies.set("rlhf_session", cookie)
    assert api.client.get("/api/v1/me").status_code == 401


def test_a_tampered_session_cookie_is_refused(api):
    api.client.post("/api/v1/session", json={"token": api.labeler})
    annotator_id, epoch, expires, signature = api.client.cookies.get("rlhf_session").split(".")
    api.client.cookies.clear()
    for forged in (
        f"{int(annotator_id) - 2}.{epoch}.{expires}.{signature}",  # someone else's id
        f"{annotator_id}.{int(epoch) + 1}.{expires}.{signature}",  # an epoch it was not made at
        f"{annotator_id}.{expires}.{signature}",
    ):  # the format before epochs
        api.client.cookies.set("rlhf_session", forged)
        response = api.client.get("/api/v1/me")
        assert response.status_code == 401 and "log in again" in response.json()["detail"]


def test_logging_out_ends_every_copy_of_the_session_but_not_the_token(api):
    first = api.client.post("/api/v1/session", json={"token": api.labeler}).cookies["rlhf_session"]
    second = api.client.post("/api/v1/session", json={"token": api.labeler}).cookies["rlhf_session"]  # another browser
    api.client.cookies.clear()
    api.client.cookies.set("rlhf_session", first)
    assert api.client.delete("/api/v1/session").status_code == 204
    for copy in (first, second):
        api.client.cookies.clear()
        api.client.cookies.set("rlhf_session", copy)
        response = api.client.get("/api/v1/me")
        assert response.status_code == 401 and "logged out" in response.json()["detail"]
    api.client.cookies.clear()
    assert api.client.get("/api/v1/me", headers=auth(api.labeler)).json()["name"] == "alice"  # the token still works
    again = api.client.post("/api/v1/session", json={"token": api.labeler})  # and logs in anew
    assert again.status_code == 200 and api.client.get("/api/v1/me").json()["name"] == "alice"


def test_logging_out_with_a_stale_cookie_leaves_the_new_session(api, database):
    from server.models import Annotator

    stale = api.client.post("/api/v1/session", json={"token": api.labeler}).cookies["rlhf_session"]
    assert api.client.delete("/api/v1/session").status_code == 204
    api.client.post("/api/v1/session", json={"token": api.labeler})
    current = api.client.cookies.get("rlhf_session")
    api.client.cookies.clear()
    api.client.cookies.set("rlhf_session", stale)
    assert api.client.delete("/api/v1/session").status_code == 204  # nothing to end: it was over
    api.client.cookies.clear()
    api.client.cookies.set("rlhf_session", current)
    me = api.client.get("/api/v1/me")
    assert me.status_code == 200
    with database.session(write=False) as session:
        assert session.get(Annotator, me.json()["id"]).session_epoch == 1  # one log-out, one step
    api.client.cookies.clear()
    assert api.client.delete("/api/v1/session").status_code == 204  # no cookie at all: still 204


def test_waiting_counts_what_the_caller_could_be_given(api):
    run = api.create_run()
    api.ready_batch(run["id"], 3)
    other = api.create_run(name="other")
    api.ready_batch(other["id"], 1)

    def waiting(token, **params):
        return api.client.get("/api/v1/queries/waiting", params=params, headers=auth(token)).json()

    assert waiting(api.labeler)["ready"] == 4 and waiting(api.labeler, run_id=run["id"])["ready"] == 3
    assert [(r["run_id"], r["ready"]) for r in waiting(api.labeler)["runs"]] == [(run["id"], 3), (other["id"], 1)]
    first = api.next(api.labeler, run_id=run["id"]).json()
    assert waiting(api.labeler, run_id=run["id"])["ready"] == 2
    assert api.label(api.labeler, first["id"], "left").status_code == 201
    assert waiting(api.teacher, run_id=run["id"])["ready"] == 2
    assert waiting(api.teacher)["runs"][1] == {"run_id": other["id"], "name": "other", "env": "walker_walk", "ready": 1}


def test_exclude_leaves_a_held_query_for_later(api):
    run = api.create_run()
    api.ready_batch(run["id"], 2)
    held = api.next(api.labeler).json()
    other = api.next(api.labeler, exclude=held["id"]).json()
    assert other["id"] != held["id"]
    assert api.next(api.labeler).json()["id"] == held["id"]  # held queries come back first
    assert api.label(api.labeler, held["id"], "right").status_code == 201  # its lease still holds
    assert api.next(api.labeler, exclude=[held["id"], other["id"]]).status_code == 204


def test_run_stats_count_choices_position_bias_and_agreement(api, database):
    from tests.server.conftest import make_token

    run = api.create_run(labels_per_query=2)
    api.ready_batch(run["id"], 4)  # every posted first segment has return 5, the second 0
    bob = make_token(database, "labeler", "bob")
    for _ in range(4):
        query = api.next(api.labeler).json()
        left_is_first = query["segments"][0]["start_step"] % 100 == 0
        api.label(api.labeler, query["id"], "left" if left_is_first else "right", response_ms=1000)  # always right
    bob_right = 0  # bob's strict answers that picked the larger return
    for choice, ms in (("left", 3000), ("left", 2000), ("equal", 5000), ("skip", 1000)):
        query = api.next(bob).json()
        api.label(bob, query["id"], choice, response_ms=ms)
        bob_right += choice == "left" and query["segments"][0]["start_step"] % 100 == 0
    stats = api.client.get(f"/api/v1/runs/{run['id']}/stats", headers=auth(api.admin)).json()
    assert stats["labels"] == 8 and sum(stats["choices"].values()) == 8
    assert stats["choices"]["equal"] == 1 and stats["choices"]["skip"] == 1
    alice = next(a for a in stats["annotators"] if a["name"] == "alice")
    bob_row = next(a for a in stats["annotators"] if a["name"] == "bob")
    assert alice["agreement"] == 1.0 and alice["judged"] == 4 and alice["median_response_ms"] == 1000
    assert bob_row["left_share"] == 1.0 and bob_row["labels"] == 4 and bob_row["judged"] == 2
    assert bob_row["median_response_ms"] == 2500  # the middle of an even count is the mean of the two
    assert bob_row["agreement"] == bob_right / 2
    assert [a["name"] for a in stats["annotators"]] == ["alice", "bob"]  # in the order they first answered
    assert api.client.get(f"/api/v1/runs/{run['id']}/stats", headers=auth(api.labeler)).status_code == 403


def test_run_stats_judge_only_pairs_with_known_different_returns(api):
    run = api.create_run()
    pairs = [([2.0, 2.0], [0.0, 1.0]), ([1.0, 1.0], [0.5, 1.5]), (None, None), ([3.0, 0.0], None)]
    queries = [{"segments": [segments(10 * i, 2, a), segments(10 * i + 5, 2, b)]} for i, (a, b) in enumerate(pairs)]
    batch = api.client.post(f"/api/v1/runs/{run['id']}/batches", json={"queries": queries}, headers=auth(api.trainer))
    assert batch.status_code == 201, batch.text
    for query in batch.json()["queries"]:
        for side in ("left", "right"):
            assert api.upload(query["id"], side, fake_mp4(f"{query['id']}-{side}")).status_code == 200
    for _ in pairs:  # always the posted second segment: wrong on the first pair, the rest unjudgeable
        query = api.next(api.labeler).json()
        second_on_left = query["segments"][0]["start_step"] % 10 == 5
        api.label(api.labeler, query["id"], "left" if second_on_left else "right")
    stats = api.client.get(f"/api/v1/runs/{run['id']}/stats", headers=auth(api.admin)).json()
    (alice,) = stats["annotators"]
    assert (alice["labels"], alice["judged"], alice["agreement"]) == (4, 1, 0.0)
    assert alice["median_response_ms"] is None and stats["choices"]["equal"] == 0
