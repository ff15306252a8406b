"""Every pair of the service's mutating requests, at once, many times: no 5xx, and the rules hold.

The service runs as a real process (`rlhf serve`): one worker on SQLite, two on PostgreSQL, so
that two requests of a pair may be answered by two processes. Each pair is played `REPS` times,
each time on a run of its own, set up directly in the database (what is raced is the two
requests, not the setup): a batch of three ready queries (two labels wanted, two skips final),
the first leased to the labeller and to the skipper, the second to the one who undoes, and a
second batch with one query waiting for its videos. The two sides of a pair start together
(a barrier) on keep-alive connections; every request's start and end are recorded, and a
repetition counts as raced when a request of one side was in flight while one of the other was.

Two of the same request are the same caller's retry: one label posted twice, two uploads of a
query's video, two posts of a batch with one Idempotency-Key, two renders of one evaluation.

After each pair: each label is counted once (the query's counts equal its label rows, each
label answers a finished lease of its own), a query is final exactly when its counts say so, a
batch is complete or closed exactly when its queries are all final, a run that is no longer
running has no open batch, and every acknowledged write is there.
"""

from __future__ import annotations

import hashlib
import itertools
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass

import httpx
import pytest
from sqlalchemy import func, select

from server import repository as repo
from server import schemas
from server.auth import Principal
from server.models import (
    Annotator,
    Assignment,
    Batch,
    Evaluation,
    InstructionsVersion,
    Label,
    Metric,
    Query,
    Run,
)
from tests.server.conftest import auth, fake_mp4, make_token

pytestmark = pytest.mark.slow

OPS = (
    "next",
    "label",
    "skip",
    "undo",
    "batch_create",
    "batch_close",
    "run_status",
    "query_video",
    "eval_video",
    "metrics",
    "progress",
    "token_revoke",
    "instructions",
)
PAIRS = list(itertools.combinations_with_replacement(OPS, 2))
REPS = 3
FINAL = set(repo.FINAL_STATUSES)


def pair_query(i: int) -> schemas.QueryIn:
    return schemas.QueryIn(
        segments=[
            schemas.SegmentIn(start_step=100 * i, length=5, true_rewards=[1.0] * 5),
            schemas.SegmentIn(start_step=100 * i + 50, length=5, true_rewards=[0.0] * 5),
        ]
    )


@dataclass
class World:
    """One repetition's run and what its requests act on."""

    rep: int
    run_id: int
    batch_id: int
    queries: list[int]  # the first batch's three ready queries
    pending: int  # the second batch's query, without videos
    labeller: tuple[int, str]  # (annotator id, token): holds a lease of queries[0]; the one revoked


@dataclass
class Request:
    op: str
    side: int
    status: int
    started: float
    ended: float
    body: dict | None = None
    detail: str = ""


@dataclass
class People:
    admin: str
    trainer: str
    trainer_id: int
    skipper: tuple[int, str]
    undoer: tuple[int, str]
    nexter: tuple[int, str]


def principal(annotator: tuple[int, str], role: str) -> Principal:
    return Principal(annotator[0], "", role)


def token_of(database, role: str, name: str) -> tuple[int, str]:
    token = make_token(database, role, name)
    with database.session(write=False) as session:
        return session.scalars(select(Annotator.id).where(Annotator.token_hash == repo.hash_token(token))).one(), token


def make_worlds(database, people: People, first_rep: int, n: int) -> list[World]:
    """`n` repetitions' runs, in one transaction, and their leases."""
    worlds = []
    with database.session(write=True) as session:
        owner = Principal(people.trainer_id, "trainer", "trainer")
        labellers = [repo.create_annotator(session, f"labeller-{first_rep + i}", "labeler") for i in range(n)]
        for i, (labeller, token) in enumerate(labellers):
            run = repo.create_run(
                session, owner, schemas.RunCreate(env="walker_walk", method="duo", labels_per_query=2, max_skips=2), 3
            )
            batch, _ = repo.create_batch(
                session, run, schemas.BatchCreate(queries=[pair_query(j) for j in range(3)]), None
            )
            second, _ = repo.create_batch(session, run, schemas.BatchCreate(queries=[pair_query(9)]), None)
            for query in batch.queries:
                for side in ("left", "right"):
                    data = fake_mp4(f"{query.id}-{side}")
                    repo.attach_video(session, query, side, hashlib.sha256(data).hexdigest(), "video/mp4", len(data))
            session.flush()
            worlds.append(
                World(
                    first_rep + i,
                    run.id,
                    batch.id,
                    [q.id for q in batch.queries],
                    second.queries[0].id,
                    (labeller.id, token),
                )
            )
        session.commit()
    with database.connection(write=True) as connection:
        for world in worlds:
            for who, expected in (
                (principal(world.labeller, "labeler"), world.queries[0]),
                (principal(people.skipper, "labeler"), world.queries[0]),
                (principal(people.undoer, "labeler"), world.queries[1]),
            ):
                lease = repo.next_query(connection, who, world.run_id, 600)
                assert lease is not None and lease.query_id == expected
        connection.commit()
    return worlds


def play(op: str, side: int, world: World, people: People, http: httpx.Client, log: list[Request]) -> None:
    """One side of a pair: the request(s) of `op` on `world`."""

    def call(method: str, path: str, token: str, **kwargs) -> dict | None:
        started = time.perf_counter()
        try:
            response = http.request(method, path, headers={**auth(token), **kwargs.pop("headers", {})}, **kwargs)
        except httpx.HTTPError as exc:
            log.append(Request(op, side, 0, started, time.perf_counter(), detail=repr(exc)))
            return None
        ended = time.perf_counter()
        body = (
            response.json()
            if response.content and response.headers.get("content-type", "").startswith("application/json")
            else None
        )
        detail = body.get("detail", "") if isinstance(body, dict) and response.status_code >= 400 else ""
        if response.status_code >= 400 and not detail:
            detail = f"(no message) {response.text[:200]}"
        log.append(
            Request(
                op,
                side,
                response.status_code,
                started,
                ended,
                body if response.status_code < 300 else None,
                str(detail),
            )
        )
        return body

    run, video = f"/api/v1/runs/{world.run_id}", {"Content-Type": "video/mp4"}
    if op == "next":
        call("GET", "/api/v1/queries/next", people.nexter[1], params={"run_id": world.run_id})
    elif op == "label":
        call("POST", f"/api/v1/queries/{world.queries[0]}/labels", world.labeller[1], json={"choice": "left"})
    elif op == "skip":
        call("POST", f"/api/v1/queries/{world.queries[0]}/labels", people.skipper[1], json={"choice": "skip"})
    elif op == "undo":  # the labelling page: the answer held back (excluded), then taken back (the pair again)
        call(
            "GET",
            "/api/v1/queries/next",
            people.undoer[1],
            params={"run_id": world.run_id, "exclude": world.queries[1]},
        )
        call("GET", "/api/v1/queries/next", people.undoer[1], params={"run_id": world.run_id})
    elif op == "batch_create":
        call(
            "POST",
            f"{run}/batches",
            people.trainer,
            json={
                "queries": [{"segments": [{"start_step": 0, "length": 5}, {"start_step": 50, "length": 5}]}],
                "withdraw_superseded": True,
            },
            headers={"Idempotency-Key": f"rep-{world.rep}"},
        )
    elif op == "batch_close":
        call("POST", f"/api/v1/batches/{world.batch_id}/close", people.trainer)
    elif op == "run_status":
        call("PATCH", run, people.trainer, json={"status": "finished"})
    elif op == "query_video":
        call(
            "PUT",
            f"/api/v1/queries/{world.pending}/videos/left",
            people.trainer,
            content=fake_mp4(f"q-{world.rep}"),
            headers=video,
        )
    elif op == "eval_video":
        call(
            "PUT",
            f"{run}/evaluations/1000/video",
            people.trainer,
            params={"queries": 3, "labels": 1},
            content=fake_mp4(f"eval-{world.rep}-{side}"),
            headers=video,
        )
    elif op == "metrics":
        call("POST", f"{run}/metrics", people.trainer, json={"step": 10, "values": {"loss": float(side)}})
    elif op == "progress":
        call("PUT", f"{run}/progress", people.trainer, json={"step": 100 + side, "updates": side})
    elif op == "token_revoke":
        call("POST", f"/api/v1/annotators/{world.labeller[0]}/revoke", people.admin)
    elif op == "instructions":  # an admin's edit of the version they saw (the run starts with none: 0)
        call("PUT", f"{run}/instructions", people.admin, json={"instructions": f"Walk, side {side}.", "version": 0})
    else:
        raise AssertionError(op)


def overlapped(requests: list[Request]) -> bool:
    """A request of one side was in flight while one of the other side was."""
    ones, others = ([r for r in requests if r.side == side] for side in (0, 1))
    return any(a.started < b.ended and b.started < a.ended for a in ones for b in others)


def check(database, worlds: list[World], requests: list[Request], pair: tuple[str, str]) -> list[str]:
    """The rules, over the pair's runs; what breaks them."""
    broken = [f"{r.op}[{r.side}]: {r.status} {r.detail}" for r in requests if r.status >= 500 or r.status == 0]
    broken += [
        f"{r.op}[{r.side}]: {r.status} without a message"
        for r in requests
        if 400 <= r.status < 500 and r.detail.startswith("(no message)")
    ]
    runs = [w.run_id for w in worlds]
    with database.session(write=False) as session:
        queries = session.scalars(select(Query).where(Query.run_id.in_(runs))).all()
        labels = session.scalars(select(Label).where(Label.run_id.in_(runs))).all()
        counted = Counter((label.query_id, label.choice == "skip") for label in labels)
        for query in queries:
            if (query.n_labels, query.n_skips) != (counted[query.id, False], counted[query.id, True]):
                broken.append(
                    f"query {query.id} counts {query.n_labels}+{query.n_skips} skips, rows "
                    f"{counted[query.id, False]}+{counted[query.id, True]}"
                )
            full = query.n_labels >= query.labels_wanted or query.n_skips >= query.max_skips
            if (query.status == "labeled") != full:
                broken.append(f"query {query.id} is {query.status} with {query.n_labels} labels, {query.n_skips} skips")
        if len({(label.query_id, label.annotator_id) for label in labels}) != len(labels):
            broken.append("an annotator's label counted twice")
        leases = {
            a.id: a
            for a in session.scalars(
                select(Assignment).where(Assignment.id.in_([label.assignment_id for label in labels] or [0]))
            )
        }
        for label in labels:
            lease = leases[label.assignment_id]
            if (lease.query_id, lease.annotator_id) != (
                label.query_id,
                label.annotator_id,
            ) or lease.finished_at is None:
                broken.append(f"label {label.id} answers no finished lease of its own")
        by_batch = defaultdict(list)
        for query in queries:
            by_batch[query.batch_id].append(query.status)
        batches = session.scalars(select(Batch).where(Batch.run_id.in_(runs))).all()
        for batch in batches:
            final = all(status in FINAL for status in by_batch[batch.id])
            if (batch.status == "open") == final:
                broken.append(f"batch {batch.id} is {batch.status} with queries {by_batch[batch.id]}")
        status = dict(session.execute(select(Run.id, Run.status).where(Run.id.in_(runs))).all())
        for batch in batches:
            if batch.status == "open" and status[batch.run_id] != "running":
                broken.append(f"run {batch.run_id} is {status[batch.run_id]} with batch {batch.id} open")
        broken += lost_writes(session, worlds, requests)
        broken += instructions_kept(session, worlds, requests, labels)
    return [f"{pair[0]} x {pair[1]}: {b}" for b in broken]


def instructions_kept(session, worlds: list[World], requests: list[Request], labels: list[Label]) -> list[str]:
    """Edits of version 0: exactly one is taken (version 1, its text, kept as the run's one version),
    a second at once is refused with a 409; a label records a version the run has had (0 before the edit, 1 under it)."""
    broken = []
    edits = [r for r in requests if r.op == "instructions"]
    if not edits:
        return broken
    for world in worlds:
        run = session.get(Run, world.run_id)
        taken = [r.body for r in edits if r.status == 200 and r.body["run_id"] == world.run_id]
        if len(taken) != 1:  # the first to lock the run's row finds version 0
            broken.append(f"run {world.run_id}: {len(taken)} edits of version 0 taken, not 1")
        if taken and (run.instructions, run.instructions_version) != (taken[0]["instructions"], 1):
            broken.append(f"run {world.run_id}: edit acknowledged as version 1, stored {run.instructions_version}")
        kept = session.execute(
            select(InstructionsVersion.version, InstructionsVersion.text).where(
                InstructionsVersion.run_id == world.run_id
            )
        ).all()
        if sorted(kept) != ([(1, taken[0]["instructions"])] if taken else []):
            broken.append(f"run {world.run_id}: versions kept {sorted(kept)}")
        for label in labels:
            if label.run_id == world.run_id and label.instructions_version not in (0, run.instructions_version):
                broken.append(f"label {label.id} records instructions version {label.instructions_version}")
    statuses = Counter(r.status for r in edits)
    if set(statuses) - {200, 409}:
        broken.append(f"instructions edits answered {dict(statuses)}")
    return broken


def lost_writes(session, worlds: list[World], requests: list[Request]) -> list[str]:
    """Every acknowledged write, as it was acknowledged."""
    lost = []
    for r in requests:
        if r.status >= 300 or r.body is None:
            continue
        body = r.body
        if r.op in ("label", "skip"):
            label = session.get(Label, body["id"])
            if label is None or (label.query_id, label.choice) != (body["query_id"], body["choice"]):
                lost.append(f"label {body['id']} acknowledged, not stored as acknowledged")
        elif r.op == "batch_create":
            batch = session.get(Batch, body["id"])
            if batch is None or batch.run_id != body["run_id"]:
                lost.append(f"batch {body['id']} acknowledged, not stored")
        elif r.op == "batch_close":
            if session.get(Batch, body["id"]).status not in ("closed", "complete"):
                lost.append(f"batch {body['id']} closed, now open")
        elif r.op == "run_status":
            if session.get(Run, body["id"]).status != "finished":
                lost.append(f"run {body['id']} finished, now not")
        elif r.op == "query_video":
            if session.get(Query, body["id"]).video_first is None:
                lost.append(f"query {body['id']}'s video acknowledged, not stored")
        elif r.op == "eval_video":
            if (
                session.scalars(
                    select(Evaluation).where(Evaluation.run_id == body["run_id"], Evaluation.step == body["step"])
                ).first()
                is None
            ):
                lost.append(f"run {body['run_id']}'s evaluation acknowledged, not stored")
        elif r.op == "next":
            if (
                session.scalars(
                    select(Assignment).where(Assignment.query_id == body["id"], Assignment.id == body["assignment_id"])
                ).first()
                is None
            ):
                lost.append(f"lease {body['assignment_id']} acknowledged, not stored")
        elif r.op == "token_revoke":
            if session.get(Annotator, body["id"]).revoked_at is None:
                lost.append(f"annotator {body['id']} revoked, not stored")
        elif r.op == "progress":
            steps = {
                x.body["step"] for x in requests if x.op == "progress" and x.body and x.body["run_id"] == body["run_id"]
            }
            if session.get(Run, body["run_id"]).progress_step not in steps:
                lost.append(f"run {body['run_id']}'s progress acknowledged, not stored")
    acknowledged = sum(1 for r in requests if r.op == "metrics" and r.status == 201)
    if any(r.op == "metrics" for r in requests):
        stored = session.scalar(
            select(func.count())
            .select_from(Metric)
            .where(Metric.run_id.in_([w.run_id for w in worlds]), Metric.name == "loss")
        )
        if stored != acknowledged:
            lost.append(f"{acknowledged} metric posts acknowledged, {stored} stored")
    return lost


@pytest.mark.parametrize("database_url", ["sqlite", "postgresql"], indirect=True)
def test_every_pair_of_mutating_requests_at_once(service_process, database, database_url, capsys):
    service_process.workers = 2 if database_url.startswith("postgresql") else 1
    service = service_process.start()
    trainer = token_of(database, "trainer", "trainer")
    people = People(
        make_token(database, "admin", "root"),
        trainer[1],
        trainer[0],
        token_of(database, "labeler", "skipper"),
        token_of(database, "labeler", "undoer"),
        token_of(database, "labeler", "nexter"),
    )
    broken: list[str] = []
    raced: dict[tuple[str, str], int] = {}
    statuses: Counter = Counter()
    started = time.monotonic()
    with (
        httpx.Client(base_url=service.url, timeout=30) as left,
        httpx.Client(base_url=service.url, timeout=30) as right,
    ):
        for number, pair in enumerate(PAIRS):
            worlds = make_worlds(database, people, number * REPS, REPS)
            requests: list[Request] = []
            raced[pair] = 0
            for world in worlds:
                logs: list[list[Request]] = [[], []]
                together = threading.Barrier(2)

                def side(index: int, world=world, logs=logs, together=together) -> None:
                    together.wait()
                    play(pair[index], index, world, people, (left, right)[index], logs[index])

                threads = [threading.Thread(target=side, args=(i,)) for i in (0, 1)]
                for thread in threads:
                    thread.start()
                for thread in threads:
                    thread.join(60)
                raced[pair] += overlapped(logs[0] + logs[1])
                requests += logs[0] + logs[1]
            statuses.update(f"{r.op} {r.status}" for r in requests)
            broken += check(database, worlds, requests, pair)
    took = time.monotonic() - started
    with capsys.disabled():
        total = sum(raced.values())
        print(
            f"\nrace matrix on {database_url.split(':')[0].split('+')[0]}: {len(PAIRS)} pairs x {REPS}, {total} of "
            f"{len(PAIRS) * REPS} repetitions overlapped in time, in {took:.1f} s"
        )
        print(
            "  fewest overlaps: "
            + ", ".join(f"{a} x {b} {n}/{REPS}" for (a, b), n in sorted(raced.items(), key=lambda kv: kv[1])[:5])
        )
        print("  answers: " + ", ".join(f"{k}: {v}" for k, v in sorted(statuses.items())))
    assert not broken, "\n".join(broken[:40])
    assert all(n >= 1 for n in raced.values()), {pair: n for pair, n in raced.items() if n == 0}
    assert total >= 0.8 * len(PAIRS) * REPS
