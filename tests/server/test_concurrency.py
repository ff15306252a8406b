"""Concurrent labelers against the service as a real process: every query labelled exactly once.

32 labelers on one worker process (SQLite and PostgreSQL), and 64 labelers on four worker
processes against PostgreSQL (leases and the feed's order must hold across processes)."""

from __future__ import annotations

import threading
from collections import Counter

import httpx
import pytest
from sqlalchemy import func, select, text
from sqlalchemy.orm import Session

from server import repository, schemas
from server.auth import Principal
from server.models import Annotator, Assignment, Batch, Label
from tests.server.conftest import auth, make_token, read_feed, seed_ready_queries

NUM_LABELERS = 32
NUM_QUERIES = 200

pytestmark = pytest.mark.slow


def test_concurrent_labelers_label_each_query_once(service_process, database):
    check_labelers(service_process, database, NUM_LABELERS)


@pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)
def test_64_labelers_on_four_workers_label_each_query_once(service_process, database):
    service_process.workers = 4
    check_labelers(service_process, database, 64)


def check_labelers(service_process, database, NUM_LABELERS: int) -> None:  # noqa: N803 (reads as the constant)
    service = service_process.start()
    trainer = make_token(database, "trainer", "trainer")
    with httpx.Client(base_url=service.url, timeout=30) as http:
        run_id, query_ids = seed_ready_queries(http, trainer, NUM_QUERIES)

    tokens = [make_token(database, "teacher", f"labeler-{i}") for i in range(NUM_LABELERS)]
    handed: dict[int, list[int]] = {i: [] for i in range(NUM_LABELERS)}  # query ids `next` gave each labeler
    acknowledged: dict[int, list[int]] = {i: [] for i in range(NUM_LABELERS)}  # label ids that got a 201
    failures: list[str] = []
    start = threading.Barrier(NUM_LABELERS)

    def labeler(index: int) -> None:
        with httpx.Client(base_url=service.url, timeout=60, headers=auth(tokens[index])) as client:
            start.wait()
            while True:
                got = client.get("/api/v1/queries/next", params={"run_id": run_id})
                if got.status_code == 204:
                    return
                if got.status_code != 200:
                    failures.append(f"next: {got.status_code} {got.text}")
                    return
                query = got.json()
                handed[index].append(query["id"])
                rewards = [sum(s["true_rewards"]) for s in query["segments"]]
                choice = "left" if rewards[0] > rewards[1] else "right" if rewards[1] > rewards[0] else "equal"
                posted = client.post(f"/api/v1/queries/{query['id']}/labels", json={"choice": choice})
                if posted.status_code != 201:
                    failures.append(f"label: {posted.status_code} {posted.text}")
                    return
                acknowledged[index].append(posted.json()["id"])

    # The trainer reads the feed by cursor while labels are being written, as it does in a run.
    followed: list[dict] = []
    labelers_done = threading.Event()

    def follow_feed() -> None:
        after = 0
        with httpx.Client(base_url=service.url, timeout=60, headers=auth(trainer)) as client:
            while True:
                finished = labelers_done.is_set()
                page = client.get(f"/api/v1/runs/{run_id}/labels", params={"after": after}).json()
                followed.extend(page["labels"])
                after = page["next_after"]
                if finished and not page["labels"]:
                    return

    follower = threading.Thread(target=follow_feed)
    follower.start()
    threads = [threading.Thread(target=labeler, args=(i,)) for i in range(NUM_LABELERS)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(120)
    labelers_done.set()
    follower.join(60)
    assert not any(t.is_alive() for t in threads), "a labeler hung"
    assert failures == []
    followed_ids = [x["id"] for x in followed]
    assert len(followed_ids) == len(set(followed_ids)), "the feed gave a label twice"
    assert sorted(followed_ids) == sorted(i for ids in acknowledged.values() for i in ids), "the feed skipped labels"

    handed_out = Counter(q for ids in handed.values() for q in ids)
    assert sorted(handed_out) == sorted(query_ids)
    assert max(handed_out.values()) == 1, "a query was handed to two labelers"
    assert sum(len(ids) for ids in acknowledged.values()) == NUM_QUERIES
    assert sum(1 for ids in handed.values() if ids) > 1, "the load did not spread over labelers"

    with httpx.Client(base_url=service.url, timeout=30) as http:
        feed = read_feed(http, trainer, run_id)
        run = http.get(f"/api/v1/runs/{run_id}", headers=auth(trainer)).json()
    assert sorted(x["id"] for x in feed) == sorted(i for ids in acknowledged.values() for i in ids)
    assert Counter(x["query_id"] for x in feed) == Counter(query_ids)
    assert (run["n_queries"], run["n_labeled"], run["n_labels"]) == (NUM_QUERIES, NUM_QUERIES, NUM_QUERIES)
    with database.session(write=False) as session:
        assert session.scalar(select(func.count(func.distinct(Label.query_id)))) == NUM_QUERIES
        assert session.scalar(select(func.count()).select_from(Label)) == NUM_QUERIES
        assert session.scalar(select(func.count()).select_from(Assignment)) == NUM_QUERIES


@pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)
def test_two_last_labels_at_once_complete_the_batch(api, database):
    """Two annotators finish a batch's last two queries in overlapping transactions: the second
    waits on the run's lock and must then see the first's query final, or the batch stays open."""
    run = api.create_run()
    batch = api.ready_batch(run["id"], 2)
    people = [make_token(database, "labeler", name) for name in ("ann", "bob")]
    leased = [api.next(token).json()["id"] for token in people]
    assert sorted(leased) == sorted(q["id"] for q in batch["queries"])
    with database.session(write=False) as session:
        principals = [
            Principal(a.id, a.name, a.role)
            for a in session.scalars(
                select(Annotator).where(Annotator.name.in_(["ann", "bob"])).order_by(Annotator.name)
            )
        ]
    first = database.engine.connect()  # a transaction held open across the second's start
    held = Session(bind=first)
    repository.submit_label(
        held, principals[0], leased[0], schemas.LabelIn(choice="left")
    )  # flushed, holds the run lock
    errors: list[BaseException] = []

    def second() -> None:
        try:
            with database.session(write=True) as session:
                repository.submit_label(session, principals[1], leased[1], schemas.LabelIn(choice="right"))
                session.commit()
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    thread = threading.Thread(target=second)
    thread.start()
    with database.engine.connect() as probe:  # wait until the second is blocked on a lock
        for _ in range(200):
            waiting = probe.execute(
                text("SELECT count(*) FROM pg_stat_activity WHERE wait_event_type = 'Lock'")
            ).scalar()
            probe.rollback()  # the activity view is a snapshot per transaction
            if waiting:
                break
            threading.Event().wait(0.05)
        else:
            pytest.fail(f"the second label never waited for the first: {errors}")
    held.commit()
    held.close()
    first.close()
    thread.join(30)
    assert not errors, errors
    with database.session(write=False) as session:
        assert session.get(Batch, batch["id"]).status == "complete"
