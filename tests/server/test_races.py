"""The races of issue 38, each driven to the interleaving that went wrong, against the real app
and a real database: every request must get its 2xx or a 4xx with a message, never a 5xx, and
no acknowledged write may be lost.

Where two transactions must overlap, the test holds one of them at a named point (a lock it
holds, a statement it has run) and waits until PostgreSQL reports the other waiting for a lock
(`pg_stat_activity`), so that the race is sure to have happened, not merely likely."""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event, func, insert, select, text
from sqlalchemy.orm import Session

from server import leases, repository, schemas
from server.auth import Principal, lookup
from server.media import MediaStore
from server.models import Annotator, Batch, Evaluation, Label, Query, Run
from server.routes import queries as query_routes
from tests.server.conftest import auth, fake_mp4, make_token
from trainer.service import ServiceClient, ServiceError

postgresql_only = pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)


@pytest.fixture
def http(app) -> Iterator[TestClient]:
    """The app as a client sees it: an unhandled error is the 500 it would get, not an exception here."""
    with TestClient(app, raise_server_exceptions=False) as client:
        yield client


def principal(database, token: str) -> Principal:
    with database.session(write=False) as session:
        return lookup(session, token)


def wait_for_a_lock_wait(database, what: str, also_done=lambda: False) -> None:
    """Until some backend waits for a lock (or `also_done()`): the race is under way."""
    with database.engine.connect() as probe:
        for _ in range(400):
            waiting = probe.execute(
                text("SELECT count(*) FROM pg_stat_activity WHERE wait_event_type = 'Lock'")
            ).scalar()
            probe.rollback()  # the activity view is a snapshot per transaction
            if waiting or also_done():
                return
            time.sleep(0.025)
    pytest.fail(f"{what} never waited for a lock")


class Pause:
    """Wraps one of repository's prepared statements: the first run of it, then a wait until released."""

    def __init__(self, prepared) -> None:
        self.prepared, self.reached, self.release = prepared, threading.Event(), threading.Event()

    def first(self, connection, params=None):
        row = self.prepared.first(connection, params)
        if not self.reached.is_set():
            self.reached.set()
            self.release.wait(30)
        return row

    def __getattr__(self, name):
        return getattr(self.prepared, name)


def in_thread(call) -> tuple[threading.Thread, list]:
    answers: list = []
    thread = threading.Thread(target=lambda: answers.append(call()))
    thread.start()
    return thread, answers


# --- finding 1: the same label posted twice at once ---------------------------------------------


@postgresql_only
def test_a_label_posted_twice_at_once_is_a_409_not_a_500(api, http, database):
    """labels_per_query=2: after the first label the query is still open, so only the check
    "labelled already?" refuses the second. It must be made after the wait for the first."""
    run = api.create_run(labels_per_query=2)
    (query,) = api.ready_batch(run["id"], 1)["queries"]
    assert api.next(api.labeler).json()["id"] == query["id"]
    alice = principal(database, api.labeler)
    held = Session(bind=database.engine.connect())
    first = repository.submit_label(held, alice, query["id"], schemas.LabelIn(choice="left"))  # not committed
    thread, answers = in_thread(
        lambda: http.post(f"/api/v1/queries/{query['id']}/labels", json={"choice": "left"}, headers=auth(api.labeler))
    )
    wait_for_a_lock_wait(database, "the second post", lambda: not thread.is_alive())
    held.commit()
    held.close()
    thread.join(30)
    (second,) = answers
    assert second.status_code == 409, second.text
    assert "already labeled" in second.json()["detail"]
    with database.session(write=False) as session:
        assert session.scalars(select(Label.id).where(Label.query_id == query["id"])).all() == [first.id]
        assert session.get(Query, query["id"]).n_labels == 1


# --- finding 2: two PUTs of one evaluation video; an upload racing the run's end ---------------


@postgresql_only
def test_two_puts_of_one_evaluation_video_at_once_both_succeed(api, http, database):
    """Two renders of one step (a resumed run renders it again while the first upload is under
    way): both requests are inside their write transactions, at the point where each looks for
    the evaluation, before either commits. (A retry of the same bytes does not race here: the
    second waits for the first on the video's row, which both upsert first.)"""
    run = api.create_run()
    both_in = threading.Barrier(2, timeout=5)
    passed: list[bool] = []
    seen: set[int] = set()

    def meet(_conn, _cursor, statement, *_):  # each upload's first statement on the evaluations
        if "evaluations" in statement and threading.get_ident() not in seen:
            seen.add(threading.get_ident())
            try:
                both_in.wait()
                passed.append(True)
            except threading.BrokenBarrierError:
                passed.append(False)

    def put(render: int):
        return http.put(
            f"/api/v1/runs/{run['id']}/evaluations/1000/video",
            params={"queries": 3, "labels": 3},
            content=fake_mp4(f"policy-{render}"),
            headers={**auth(api.trainer), "Content-Type": "video/mp4"},
        )

    event.listen(database.engine, "before_cursor_execute", meet)
    try:
        threads = [in_thread(lambda i=i: put(i)) for i in range(2)]
        for thread, _ in threads:
            thread.join(30)
    finally:
        event.remove(database.engine, "before_cursor_execute", meet)
    answers = threads[0][1] + threads[1][1]
    assert passed == [True, True], "the two uploads did not overlap"
    assert sorted(a.status_code for a in answers) == [200, 200], [a.text for a in answers]
    with database.session(write=False) as session:
        (stored,) = session.scalars(select(Evaluation)).all()
    assert stored.video in {hashlib.sha256(fake_mp4(f"policy-{i}")).hexdigest() for i in range(2)}


def test_an_evaluation_upload_racing_the_runs_end_is_refused(api, http, database, monkeypatch):
    """The run is marked finished after the upload's first check and before its write: the write
    must see it (under the run's row lock), or a finished run takes an evaluation."""
    run = api.create_run()
    save, finished = MediaStore.save, []

    def save_then_finish(self, data, content_type):
        if not finished:
            with database.session(write=True) as session:
                repository.set_run_status(session, session.get(Run, run["id"]), "finished")
                session.commit()
            finished.append(True)
        return save(self, data, content_type)

    monkeypatch.setattr(MediaStore, "save", save_then_finish)
    late = http.put(
        f"/api/v1/runs/{run['id']}/evaluations/0/video",
        params={"queries": 0, "labels": 0},
        content=fake_mp4("late"),
        headers={**auth(api.trainer), "Content-Type": "video/mp4"},
    )
    assert finished and late.status_code == 409, late.text
    assert "finished" in late.json()["detail"]
    with database.session(write=False) as session:
        assert session.scalar(select(func.count()).select_from(Evaluation)) == 0


# --- finding 3: a label and the run's end at once ------------------------------------------------


@postgresql_only
def test_a_label_while_the_run_is_marked_finished_is_no_deadlock(api, http, database, monkeypatch):
    """The label has run its first statement (its locks taken) when the trainer marks the run
    finished; the PATCH must wait for the label, not the other way round as well."""
    run = api.create_run()
    batch = api.ready_batch(run["id"], 2)
    leased = api.next(api.labeler).json()["id"]
    pause = Pause(leases._label_read_statement())
    monkeypatch.setattr(leases, "_label_read_statement", lambda: pause)
    labelling, label = in_thread(
        lambda: http.post(f"/api/v1/queries/{leased}/labels", json={"choice": "left"}, headers=auth(api.labeler))
    )
    assert pause.reached.wait(30)
    finishing, patch = in_thread(
        lambda: http.patch(f"/api/v1/runs/{run['id']}", json={"status": "finished"}, headers=auth(api.trainer))
    )
    wait_for_a_lock_wait(database, "marking the run finished", lambda: not finishing.is_alive())
    pause.release.set()
    labelling.join(30)
    finishing.join(30)
    assert [label[0].status_code, patch[0].status_code] == [201, 200], [label[0].text, patch[0].text]
    with database.session(write=False) as session:
        assert session.get(Batch, batch["id"]).status == "closed"
        statuses = dict(session.execute(select(Query.id, Query.status).where(Query.batch_id == batch["id"])).all())
        assert statuses[leased] == "labeled" and sorted(statuses.values()) == ["expired", "labeled"]
        assert session.scalar(select(func.count()).select_from(Label)) == 1


# --- finding 4: runs with no task reward ---------------------------------------------------------


def no_reward_run_with_a_pair(api) -> dict:
    run = api.client.post(
        "/api/v1/runs", json={"env": "quadruped_walk", "method": "duo", "task_reward": False}, headers=auth(api.trainer)
    ).json()
    plain = {"segments": [{"start_step": 0, "length": 5}, {"start_step": 50, "length": 5}]}
    batch = api.client.post(f"/api/v1/runs/{run['id']}/batches", json={"queries": [plain]}, headers=auth(api.trainer))
    (query,) = batch.json()["queries"]
    for side in ("left", "right"):
        assert api.upload(query["id"], side, fake_mp4(f"{query['id']}-{side}")).status_code == 200
    return run


def test_a_scripted_teacher_with_an_admin_token_is_refused_before_it_leases(app, api):
    """An admin is a person to the service: it is handed the pairs of a run with no task reward,
    which a scripted teacher cannot answer, and its labels would be stored as a person's."""
    from trainer.rest_teacher import RestTeacher

    no_reward_run_with_a_pair(api)
    client = ServiceClient("http://testserver", api.admin, http=TestClient(app))
    teacher = RestTeacher(client, "oracle")
    with pytest.raises(ServiceError) as refused:  # as `rlhf teacher` runs it
        teacher.check_role()
        teacher.run(max_labels=1)
    assert "'teacher' token" in str(refused.value)
    assert api.next(api.labeler).status_code == 200  # the person's pair was not leased away


def test_a_run_with_no_task_reward_takes_no_metrics_of_the_task_reward(api):
    run = api.client.post(
        "/api/v1/runs", json={"env": "quadruped_walk", "method": "duo", "task_reward": False}, headers=auth(api.trainer)
    ).json()
    for name in ("eval_return", "onpolicy_accuracy", "eval_success", "onpolicy_rank_corr"):
        refused = api.client.post(
            f"/api/v1/runs/{run['id']}/metrics", json={"step": 10, "values": {name: 1.0}}, headers=auth(api.trainer)
        )
        assert refused.status_code == 422, refused.text
        assert name in refused.json()["detail"] and "no task reward" in refused.json()["detail"]
    stored = api.client.post(
        f"/api/v1/runs/{run['id']}/metrics",
        json={"step": 10, "values": {"learned_return": 3.0, "reward_accuracy": 0.8}},
        headers=auth(api.trainer),
    )
    assert stored.status_code == 201
    names = {m["name"] for m in api.client.get(f"/api/v1/runs/{run['id']}/metrics", headers=auth(api.trainer)).json()}
    assert names == {"learned_return", "reward_accuracy"}
    rewarded = api.create_run()
    assert (
        api.client.post(
            f"/api/v1/runs/{rewarded['id']}/metrics",
            json={"step": 10, "values": {"eval_return": 1.0}},
            headers=auth(api.trainer),
        ).status_code
        == 201
    )


# --- the last line of defence --------------------------------------------------------------------


def test_an_integrity_error_that_reaches_the_app_is_a_409_and_logged(api, http, database, monkeypatch, caplog):
    """A constraint that the service's own checks missed: a token made twice (the same hash)."""
    monkeypatch.setattr(repository, "new_token", lambda: "rlhf_the-same-token")
    made = http.post("/api/v1/annotators", json={"name": "one", "role": "labeler"}, headers=auth(api.admin))
    assert made.status_code == 201
    with caplog.at_level(logging.WARNING, logger="rlhf.server"):
        again = http.post("/api/v1/annotators", json={"name": "two", "role": "labeler"}, headers=auth(api.admin))
    assert again.status_code == 409, again.text
    assert "conflicts with" in again.json()["detail"]
    assert any("integrity" in r.getMessage().lower() for r in caplog.records)
    with database.session(write=False) as session:
        assert session.scalar(select(func.count()).select_from(Annotator).where(Annotator.name == "two")) == 0


def test_an_integrity_error_on_the_hot_path_is_a_409(api, http, database, monkeypatch):
    """The label route answered past FastAPI (server/hotpath.py) gets the same answer."""
    run = api.create_run()
    (query,) = api.ready_batch(run["id"], 1)["queries"]
    assert api.next(api.labeler).status_code == 200
    with database.session(write=False) as session:
        taken = session.scalars(select(Annotator.token_hash)).first()

    def violating(connection, caller, query_id, data):  # a real violation, from the database itself
        connection.execute(insert(Annotator).values(name="dup", role="labeler", token_hash=taken))

    monkeypatch.setattr(query_routes.repo, "submit_label", violating)
    answer = http.post(f"/api/v1/queries/{query['id']}/labels", json={"choice": "left"}, headers=auth(api.labeler))
    assert answer.status_code == 409, answer.text
    assert "conflicts with" in answer.json()["detail"]


@pytest.mark.slow
@postgresql_only
def test_one_annotator_posting_each_label_8_times_at_once_over_two_workers(service_process, database):
    """The issue's reproduction from outside: 12 queries, two labels wanted each, one annotator
    posting the same label 8 times at once. Each query takes one label; the other 7 are 409s
    (before the fix: 48 of 96 posts were answered 500)."""
    import httpx

    service_process.workers = 2
    service = service_process.start()
    trainer, person = make_token(database, "trainer", "trainer"), make_token(database, "labeler", "person")
    with httpx.Client(base_url=service.url, timeout=30) as client:
        run = client.post(
            "/api/v1/runs", json={"env": "walker_walk", "method": "duo", "labels_per_query": 2}, headers=auth(trainer)
        ).json()
        queries = [
            {"segments": [{"start_step": i, "length": 5}, {"start_step": i + 50, "length": 5}]} for i in range(12)
        ]
        batch = client.post(
            f"/api/v1/runs/{run['id']}/batches", json={"queries": queries}, headers=auth(trainer)
        ).json()
        for query in batch["queries"]:
            for side in ("left", "right"):
                client.put(
                    f"/api/v1/queries/{query['id']}/videos/{side}",
                    content=fake_mp4("v"),
                    headers={**auth(trainer), "Content-Type": "video/mp4"},
                ).raise_for_status()
        leased = []
        while (
            got := client.get(
                "/api/v1/queries/next", params={"run_id": run["id"], "exclude": leased[-20:]}, headers=auth(person)
            )
        ).status_code == 200 and len(leased) < 12:
            leased.append(got.json()["id"])
    assert len(leased) == 12
    answers: dict[int, list[int]] = {query_id: [] for query_id in leased}
    start = threading.Barrier(8)

    def post(query_id: int) -> None:
        with httpx.Client(base_url=service.url, timeout=30, headers=auth(person)) as client:
            start.wait()
            answers[query_id].append(
                client.post(f"/api/v1/queries/{query_id}/labels", json={"choice": "left"}).status_code
            )

    for query_id in leased:
        threads = [threading.Thread(target=post, args=(query_id,)) for _ in range(8)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(60)
    assert all(sorted(codes) == [201] + [409] * 7 for codes in answers.values()), answers
    with database.session(write=False) as session:
        assert session.scalar(select(func.count()).select_from(Label)) == 12
