"""The trainer's service label source against the real app: outcomes, skips, cursor, retries."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from tests.server.conftest import auth, fake_mp4, make_token
from trainer.labels import PendingQuery, SessionContext
from trainer.service import ServiceClient, ServiceError, ServiceLabelSource


def pending(key: int, start: int, length: int = 5) -> PendingQuery:
    inputs = np.zeros((length, 3), np.float32)
    return PendingQuery(
        key,
        start,
        start + 100,
        inputs,
        inputs,
        np.full(length, 1.0),
        np.full(length, 0.0),
        selection={"scheme": "duo", "interval_length": np.float32(0.25), "k": np.int64(3)},
    )


@pytest.fixture
def link(app, api):
    http = TestClient(app)
    client = ServiceClient("http://testserver", api.trainer, http=http)
    run = client.create_run("walker_walk", "duo", None, {})
    source = ServiceLabelSource(client, run["id"], max_skips=run["max_skips"], wait=False)
    yield api, source, run
    http.close()


def answer(api, token: str, start_of_wanted: int | None, choice_if_none: str = "equal") -> dict:
    """Take the next query and label it so that its canonical outcome names the segment starting at
    `start_of_wanted` (None: answer `choice_if_none`), whatever side the service showed it on."""
    query = api.next(token).json()
    if start_of_wanted is None:
        choice = choice_if_none
    else:
        choice = "left" if query["segments"][0]["start_step"] == start_of_wanted else "right"
    response = api.label(token, query["id"], choice)
    assert response.status_code == 201, response.text
    return response.json()


def upload_all(api, query_ids):
    for query_id in query_ids:
        for side in ("left", "right"):
            assert api.upload(query_id, side, fake_mp4(f"{query_id}{side}")).status_code == 200


def test_outcomes_become_targets_whatever_side_was_shown(link):
    api, source, run = link
    ids = source.submit([pending(7, 0), pending(8, 1000), pending(9, 2000)], SessionContext(0.3, 5))
    upload_all(api, ids)
    answer(api, api.labeler, 0)  # the first segment of query 7
    answer(api, api.labeler, 1100)  # the second segment of query 8
    answer(api, api.labeler, None, "equal")  # query 9
    assert sorted(source.collect()) == [(7, 0.0), (8, 1.0), (9, 0.5)]
    assert source.collect() == []  # nothing is handed over twice
    batch = api.client.get(f"/api/v1/runs/{run['id']}/batches", headers=auth(api.admin)).json()[0]
    query = api.client.get(f"/api/v1/batches/{batch['id']}", headers=auth(api.admin)).json()["queries"][0]
    assert query["selection"] == {"scheme": "duo", "interval_length": 0.25, "k": 3}
    assert query["reference_step_reward"] == pytest.approx(0.3) and query["segments"][0]["true_rewards"] == [1.0] * 5


def test_skips_wait_for_another_answer_until_the_limit(link, database):
    api, source, run = link
    (query_id,) = source.submit([pending(1, 0)], SessionContext(0.0, 5))
    upload_all(api, [query_id])
    labelers = [make_token(database, "labeler", f"l{i}") for i in range(run["max_skips"])]
    answer(api, labelers[0], None, "skip")
    assert source.collect() == []  # skipped once: it goes back to the pool, no answer yet
    for token in labelers[1:]:
        answer(api, token, None, "skip")
    (answered,) = source.collect()
    assert answered[0] == 1 and math.isnan(answered[1])  # skipped for good: final, never trained on


def test_a_run_made_with_max_skips_1_takes_one_skip_as_final(app, api):
    """One annotator (`rlhf train --max-skips 1`, the demo's teacher): nobody else would get the pair."""
    with TestClient(app) as http:
        client = ServiceClient("http://testserver", api.trainer, http=http)
        run = client.create_run("walker_walk", "duo", None, {}, max_skips=1)
        assert run["max_skips"] == 1
        source = ServiceLabelSource(client, run["id"], max_skips=run["max_skips"], wait=False)
        first, second = source.submit([pending(1, 0), pending(2, 1000)], SessionContext(0.0, 5))
        upload_all(api, [first, second])
        answer(api, api.labeler, None, "skip")
        (answered,) = source.collect()
        assert answered[0] == 1 and math.isnan(answered[1])
        assert api.next(api.labeler).json()["id"] == second  # the skipped one is not handed out again
        batch = client.batches(run["id"])[0]
        assert batch["n_labeled"] == 1 and batch["n_skipped_out"] == 1


def test_a_resumed_source_reads_on_from_its_cursor_and_reposts_nothing(link, app):
    api, source, run = link
    context = SessionContext(0.0, 5)
    ids = source.submit([pending(1, 0), pending(2, 1000)], context)
    upload_all(api, ids)
    checkpoint = source.state_dict()  # taken after the post, before any label
    answer(api, api.labeler, 0)
    assert source.collect() == [(1, 0.0)]
    # a trainer that crashed here resumes from the checkpoint: same batch, same labels, once
    resumed = ServiceLabelSource(
        ServiceClient("http://testserver", api.trainer, http=TestClient(app)),
        run["id"],
        max_skips=run["max_skips"],
        wait=False,
    )
    resumed.load_state_dict(checkpoint)
    answer(api, api.labeler, 1100)
    assert sorted(resumed.collect()) == [(1, 0.0), (2, 1.0)]
    stale = ServiceLabelSource(resumed.client, run["id"], max_skips=3, wait=False)
    stale.load_state_dict({**checkpoint, "batches_posted": 0})  # a session repeated after a crash
    assert stale.submit([pending(1, 0), pending(2, 1000)], context) == ids  # the Idempotency-Key returns the same batch
    counts = api.counts()
    assert counts["queries"] == 2 and counts["labels"] == 2
    other = ServiceLabelSource(resumed.client, run["id"], max_skips=3, wait=False)
    other.load_state_dict({**checkpoint, "batches_posted": 0})
    with pytest.raises(ServiceError, match="different batch under Idempotency-Key 'session-0'"):
        other.submit([pending(1, 5), pending(2, 1000)], context)  # not the session that was posted


def test_a_wrong_run_checkpoint_is_refused(link):
    _, source, run = link
    with pytest.raises(ValueError, match="belongs to service run"):
        source.load_state_dict({**source.state_dict(), "run_id": run["id"] + 1})


def test_client_errors_name_the_call_and_the_detail(link):
    _, source, _ = link
    segments = [{"start_step": 0, "length": 5}] * 2
    with pytest.raises(ServiceError, match=r"POST /api/v1/runs/999999/batches: 404 .*run"):
        source.client.post_batch(999999, [{"segments": segments}], key="k")
    with pytest.raises(ServiceError, match=r"422 .*at least 2 items"):
        source.client.post_batch(source.run_id, [{"segments": []}], key="k")


def test_an_unreachable_service_is_retried_then_reported():
    from tests.conftest import free_port

    client = ServiceClient(f"http://127.0.0.1:{free_port()}", "rlhf_x", retry_for_s=1.0)
    started = time.monotonic()
    with pytest.raises(ServiceError, match=r"did not answer for 1 s \(ConnectError"):
        client.me()
    assert 0.5 < time.monotonic() - started < 5  # it backed off and retried within its window
    client.close()


def stored_query(api, run_id: int, query_id: int) -> dict:
    (batch,) = api.client.get(f"/api/v1/runs/{run_id}/batches", headers=auth(api.admin)).json()
    queries = api.client.get(f"/api/v1/batches/{batch['id']}", headers=auth(api.admin)).json()["queries"]
    return next(q for q in queries if q["id"] == query_id)


@pytest.fixture
def three_per_query(app, api):
    http = TestClient(app)
    client = ServiceClient("http://testserver", api.trainer, http=http)
    run = client.create_run("walker_walk", "duo", None, {}, labels_per_query=3)
    assert run["labels_per_query"] == 3
    source = ServiceLabelSource(
        client, run["id"], max_skips=run["max_skips"], labels_per_query=run["labels_per_query"], wait=False
    )
    yield api, source, run, app
    http.close()


def test_several_answers_to_a_query_are_averaged_once_it_is_final(three_per_query, database):
    api, source, run, app = three_per_query
    (query_id,) = source.submit([pending(4, 0)], SessionContext(0.0, 5))
    upload_all(api, [query_id])
    people = [make_token(database, "labeler", f"p{i}") for i in range(3)]
    answer(api, people[0], 0)  # first
    assert source.collect() == []  # the service still wants two more answers
    checkpoint = source.state_dict()
    answer(api, people[1], 0)  # first
    resumed = ServiceLabelSource(
        ServiceClient("http://testserver", api.trainer, http=TestClient(app)),
        run["id"],
        max_skips=run["max_skips"],
        labels_per_query=3,
        wait=False,
    )
    resumed.load_state_dict(checkpoint)  # the first answer comes from the checkpoint, the rest from the feed
    assert resumed.collect() == []
    answer(api, people[2], 100)  # second
    ((key, target),) = resumed.collect()
    assert key == 4 and target == pytest.approx(1 / 3)  # two of three said the first segment
    assert resumed.collect() == []
    query = stored_query(api, run["id"], query_id)
    assert query["status"] == "labeled" and len(query["labels"]) == 3


def test_a_query_final_by_skips_keeps_the_answers_it_got(three_per_query, database):
    api, source, run, _ = three_per_query
    (query_id,) = source.submit([pending(5, 0)], SessionContext(0.0, 5))
    upload_all(api, [query_id])
    people = [make_token(database, "labeler", f"q{i}") for i in range(1 + run["max_skips"])]
    answer(api, people[0], 100)  # second
    for token in people[1:-1]:
        answer(api, token, None, "skip")
    assert source.collect() == []  # one skip short of final
    answer(api, people[-1], None, "skip")
    assert source.collect() == [(5, 1.0)]
    assert stored_query(api, run["id"], query_id)["status"] == "labeled"


def test_a_batch_closed_in_the_service_is_answered_with_what_it_got(app, api, database):
    client = ServiceClient("http://testserver", api.trainer, http=TestClient(app))
    run = client.create_run("walker_walk", "duo", None, {}, labels_per_query=3)
    source = ServiceLabelSource(
        client,
        run["id"],
        max_skips=run["max_skips"],
        labels_per_query=3,
        wait=True,
        timeout_s=30,
        poll_s=0.05,
        status_every_s=0,
    )
    ids = source.submit([pending(1, 0), pending(2, 1000), pending(3, 2000)], SessionContext(0.0, 5))
    upload_all(api, ids)
    people = [make_token(database, "labeler", f"c{i}") for i in range(3)]
    for token in people:  # query 1 gets all three answers
        query = api.next(token).json()
        assert query["id"] == ids[0]
        api.label(token, ids[0], "left" if query["segments"][0]["start_step"] == 100 else "right")  # the second segment
    query = api.next(people[0]).json()  # query 2 gets one answer, query 3 none
    assert query["id"] == ids[1]
    api.label(people[0], ids[1], "left" if query["segments"][0]["start_step"] == 1000 else "right")  # the first
    checkpoint = source.state_dict()
    batch_id = stored_query(api, run["id"], ids[0])["batch_id"]
    closed = api.client.post(f"/api/v1/batches/{batch_id}/close", headers=auth(api.trainer))
    assert closed.status_code == 200, closed.text
    answers = dict(source.collect(wait=True))  # returns at once: nothing is left to wait for
    assert answers[1] == 1.0 and answers[2] == 0.0 and math.isnan(answers[3]) and not source.state.keys
    resumed = ServiceLabelSource(
        client, run["id"], max_skips=run["max_skips"], labels_per_query=3, wait=False, status_every_s=0
    )
    resumed.load_state_dict(checkpoint)  # a trainer resumed from before the close sees the same
    again = dict(resumed.collect())
    assert again.keys() == answers.keys() and again[1] == 1.0 and again[2] == 0.0 and math.isnan(again[3])


def test_answers_are_dated_by_the_sessions_step_and_the_trainers_progress(app, api):
    client = ServiceClient("http://testserver", api.trainer, http=TestClient(app))
    run = client.create_run("walker_walk", "duo", None, {})
    source = ServiceLabelSource(client, run["id"], max_skips=run["max_skips"], wait=False, progress_every_s=3600)
    ids = source.submit([pending(1, 0), pending(2, 1000)], SessionContext(0.0, 5, step=4000, updates=3500))
    upload_all(api, ids)
    source.progress(4700, 4150)  # sent: the first report
    source.progress(4900, 4350)  # not sent: within progress_every_s of the last
    assert client.get_run(run["id"])["progress_step"] == 4700
    answer(api, api.labeler, 0)
    (label,) = client.labels(run["id"], 0)[0]
    assert (label["age_steps"], label["age_updates"]) == (700, 650)


def test_a_withdrawing_session_hands_the_loop_back_the_queries_nobody_had(app, api):
    client = ServiceClient("http://testserver", api.trainer, http=TestClient(app))
    run = client.create_run("walker_walk", "duo", None, {})
    source = ServiceLabelSource(client, run["id"], max_skips=run["max_skips"], wait=False, withdraw_superseded=True)
    first = source.submit([pending(1, 0), pending(2, 1000), pending(3, 2000)], SessionContext(0.0, 5, 100, 100))
    upload_all(api, first)
    answer(api, api.labeler, 0)  # query 1 answered; query 2 handed out and held
    held = api.next(api.labeler).json()["id"]
    assert source.withdrawn() == []
    source.submit([pending(4, 3000)], SessionContext(0.0, 5, 400, 400))
    assert source.withdrawn() == [3] and source.withdrawn() == []  # handed over once
    assert source.collect() == [(1, 0.0)] and sorted(source.state.keys.values()) == [2, 4]
    assert held == first[1] and first[2] not in source.state.keys and first[2] not in source.pending_queries


def test_a_paced_teacher_answers_as_slowly_as_told_and_as_an_unpaced_one_would(app, api):
    from trainer.rest_teacher import Pace, RestTeacher

    answers = {}
    for pace in (None, Pace(0.4)):
        client = ServiceClient("http://testserver", api.trainer, http=TestClient(app))
        run = client.create_run("walker_walk", "duo", None, {})
        source = ServiceLabelSource(client, run["id"], max_skips=run["max_skips"], wait=False)
        upload_all(api, source.submit([pending(i, 1000 * i) for i in range(3)], SessionContext(1.0, 5)))
        teacher = ServiceClient("http://testserver", api.teacher, http=TestClient(app))
        started = time.monotonic()
        RestTeacher(teacher, "noisy", run_id=run["id"], seed=7, pace=pace).run(max_labels=3)
        took = time.monotonic() - started
        labels = client.labels(run["id"], 0)[0]
        answers[pace] = sorted(source.collect())
        assert len(labels) == 3
        if pace is None:
            assert took < 1.2
        else:
            assert took >= 1.2 and all(label["response_ms"] >= 400 for label in labels)
    assert answers[None] == answers[Pace(0.4)]  # the delays have a generator of their own
