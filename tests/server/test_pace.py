"""Pacing in the service, against both databases: the trainer's progress, each label's age,
queries withdrawn by a later batch, and the run's pace (rates and ages) for the dashboard."""

from __future__ import annotations

import json

import pytest

from tests.server.conftest import auth, fake_mp4, make_token, segments


def post_batch(api, run_id: int, num_queries: int, *, key: str | None = None, **fields) -> dict:
    queries = [
        {"segments": [segments(100 * i, 5, [1.0] * 5), segments(100 * i + 50, 5, [0.0] * 5)]}
        for i in range(num_queries)
    ]
    headers = auth(api.trainer) | ({"Idempotency-Key": key} if key else {})
    response = api.client.post(f"/api/v1/runs/{run_id}/batches", json={"queries": queries, **fields}, headers=headers)
    assert response.status_code in (200, 201), response.text
    return response.json()


def make_ready(api, batch: dict) -> None:
    for query in batch["queries"]:
        for side in ("left", "right"):
            assert api.upload(query["id"], side, fake_mp4(f"{query['id']}{side}")).status_code == 200


def progress(api, run_id: int, step: int, updates: int, token: str | None = None):
    return api.client.put(
        f"/api/v1/runs/{run_id}/progress", json={"step": step, "updates": updates}, headers=auth(token or api.trainer)
    )


def feed(api, run_id: int) -> list[dict]:
    return api.client.get(f"/api/v1/runs/{run_id}/labels", headers=auth(api.trainer)).json()["labels"]


def export(api, run_id: int) -> list[dict]:
    response = api.client.get(f"/api/v1/runs/{run_id}/export", headers=auth(api.admin))
    return [json.loads(line) for line in response.text.splitlines()]


def test_each_label_records_how_old_its_query_was(api):
    run = api.create_run()
    batch = post_batch(api, run["id"], 2, step=1000, updates=900)
    assert (batch["step"], batch["updates"]) == (1000, 900)
    make_ready(api, batch)
    assert api.client.get(f"/api/v1/runs/{run['id']}", headers=auth(api.trainer)).json()["progress_step"] == 1000
    first = api.next(api.labeler).json()
    label = api.label(api.labeler, first["id"], "left").json()
    assert (label["age_steps"], label["age_updates"]) == (0, 0) and 0 <= label["age_s"] < 60
    reported = progress(api, run["id"], 1600, 1450)
    assert reported.status_code == 200 and reported.json()["step"] == 1600
    second = api.next(api.labeler).json()
    label = api.label(api.labeler, second["id"], "right").json()
    assert (label["age_steps"], label["age_updates"]) == (600, 550)
    assert [(x["age_steps"], x["age_updates"]) for x in feed(api, run["id"])] == [(0, 0), (600, 550)]
    exported = [x for line in export(api, run["id"]) if line["type"] == "query" for x in line["labels"]]
    assert sorted(x["age_steps"] for x in exported) == [0, 600]
    # a trainer that sends no step (an older one): the age in seconds only
    old = api.create_run()
    batch = post_batch(api, old["id"], 1)
    make_ready(api, batch)
    label = api.label(api.labeler, api.next(api.labeler, run_id=old["id"]).json()["id"], "left").json()
    assert label["age_steps"] is None and label["age_updates"] is None and label["age_s"] >= 0


@pytest.mark.parametrize(
    ("body", "status", "fragment"),
    [
        ({"step": -1, "updates": 0}, 422, "greater than or equal to 0"),
        ({"step": 10}, 422, "Field required"),
        ({"step": 10, "updates": 2**31}, 422, "less than or equal to"),
        ({"step": 10, "updates": 1, "extra": 1}, 422, "Extra inputs are not permitted"),
    ],
)
def test_a_bad_progress_report_is_refused_and_changes_nothing(api, body, status, fragment):
    run = api.create_run()
    assert progress(api, run["id"], 50, 40).status_code == 200
    response = api.client.put(f"/api/v1/runs/{run['id']}/progress", json=body, headers=auth(api.trainer))
    assert response.status_code == status and fragment in response.text
    got = api.client.get(f"/api/v1/runs/{run['id']}", headers=auth(api.trainer)).json()
    assert (got["progress_step"], got["progress_updates"]) == (50, 40)


def test_progress_is_the_owning_trainers_and_only_while_the_run_runs(api, database):
    run = api.create_run()
    other = make_token(database, "trainer", "trainer-2")
    assert progress(api, run["id"], 5, 5, other).status_code == 403
    assert progress(api, run["id"], 5, 5, api.labeler).status_code == 403
    assert progress(api, 999_999, 5, 5).status_code == 404
    api.client.patch(f"/api/v1/runs/{run['id']}", json={"status": "finished"}, headers=auth(api.trainer))
    refused = progress(api, run["id"], 5, 5)
    assert refused.status_code == 409 and "is finished" in refused.json()["detail"]
    assert api.client.get(f"/api/v1/runs/{run['id']}", headers=auth(api.admin)).json()["progress_step"] is None


def test_a_new_batch_withdraws_the_queries_nobody_was_handed(api):
    run = api.create_run()
    first = post_batch(api, run["id"], 4, key="session-0", step=100, updates=100)
    make_ready(api, {"queries": first["queries"][:3]})  # the fourth is still pending (no videos)
    labelled = api.next(api.labeler).json()["id"]
    assert api.label(api.labeler, labelled, "left").status_code == 201
    leased = api.next(api.labeler).json()["id"]  # handed out, not answered yet
    untouched = [q["id"] for q in first["queries"] if q["id"] not in (labelled, leased)]
    second = post_batch(api, run["id"], 2, key="session-1", step=400, updates=400, withdraw_superseded=True)
    assert second["withdrew"] == untouched and len(untouched) == 2  # a ready one and the pending one
    again = post_batch(api, run["id"], 2, key="session-1", step=400, updates=400, withdraw_superseded=True)
    assert again["id"] == second["id"] and again["withdrew"] == untouched  # a retried post: the same, nothing more
    statuses = {
        q["id"]: q["status"]
        for q in api.client.get(f"/api/v1/batches/{first['id']}", headers=auth(api.trainer)).json()["queries"]
    }
    assert [statuses[q] for q in untouched] == ["withdrawn", "withdrawn"] and statuses[labelled] == "labeled"
    refused = api.label(make_token(api.database, "labeler", "bob"), untouched[0], "left")
    assert refused.status_code == 409 and "withdrawn" in refused.json()["detail"]
    assert api.upload(untouched[1], "left", fake_mp4("late")).status_code == 409  # a late render is refused
    # the lease held meanwhile is kept, and its answer completes the first batch
    assert api.label(api.labeler, leased, "right").status_code == 201
    batches = api.client.get(f"/api/v1/runs/{run['id']}/batches", headers=auth(api.trainer)).json()
    assert [(b["status"], b["n_labeled"], b["n_withdrawn"], b["withdrew"]) for b in batches] == [
        ("complete", 2, 2, []),
        ("open", 0, 0, untouched),
    ]
    got = api.client.get(f"/api/v1/runs/{run['id']}", headers=auth(api.trainer)).json()
    assert (got["n_queries"], got["n_withdrawn"], got["n_labeled"]) == (6, 2, 2)
    exported = {line["id"]: line["status"] for line in export(api, run["id"]) if line["type"] == "query"}
    assert [exported[q] for q in untouched] == ["withdrawn", "withdrawn"] and len(exported) == 6
    make_ready(api, second)
    assert api.next(api.labeler).json()["id"] in {q["id"] for q in second["queries"]}  # never a withdrawn one


def test_without_the_flag_a_new_batch_withdraws_nothing(api):
    run = api.create_run()
    make_ready(api, post_batch(api, run["id"], 2))
    assert post_batch(api, run["id"], 1)["withdrew"] == []
    assert api.client.get(f"/api/v1/runs/{run['id']}", headers=auth(api.trainer)).json()["n_withdrawn"] == 0


def test_the_runs_pace(api):
    run = api.create_run()
    empty = api.client.get(f"/api/v1/runs/{run['id']}/pace", headers=auth(api.trainer)).json()
    assert (empty["asked"], empty["labels"], empty["ask_per_min"], empty["timeline"]) == (0, 0, None, [])
    first = post_batch(api, run["id"], 3, step=1000, updates=1000)
    make_ready(api, first)
    for step, choice in ((1200, "left"), (1500, "right")):
        progress(api, run["id"], step, step)
        assert api.label(api.labeler, api.next(api.labeler).json()["id"], choice).status_code == 201
    post_batch(api, run["id"], 2, step=2000, updates=2000, withdraw_superseded=True)  # withdraws the third
    pace = api.client.get(f"/api/v1/runs/{run['id']}/pace", params={"window_s": 600}, headers=auth(api.admin)).json()
    assert (pace["asked"], pace["answered"], pace["unanswered"], pace["withdrawn"], pace["labels"]) == (4, 2, 2, 1, 2)
    assert pace["age_steps"] == {"labels": 2, "mean": 350.0, "median": 350.0, "p90": 470.0}
    assert pace["age_updates"]["median"] == 350.0 and pace["age_s"]["labels"] == 2
    assert [a["step"] for a in pace["ages"]] == [1200, 1500] and pace["progress_step"] == 2000
    assert [(p["asked"], p["labels"]) for p in pace["timeline"]] == [(3, 0), (3, 1), (3, 2), (4, 2)]
    # the run is seconds old: its recent rates are over its life so far, not over ten minutes
    assert 0 < pace["recent_window_s"] < 600 and pace["window_s"] == 600
    minutes = pace["recent_window_s"] / 60
    assert pace["recent_ask_per_min"] == pytest.approx(4 / minutes) and pace["recent_answer_per_min"] == pytest.approx(
        2 / minutes
    )
    assert pace["recent_ask_per_min"] > 4 / 10  # (over ten minutes it would have read 0.4)
    assert pace["ask_per_min"] > 0 and pace["answer_per_min"] > 0
    assert (
        api.client.get(f"/api/v1/runs/{run['id']}/pace", params={"window_s": 5}, headers=auth(api.admin)).status_code
        == 422
    )
