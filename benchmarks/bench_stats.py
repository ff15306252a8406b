"""`make bench-stats`: time of a run's statistics (`GET /api/v1/runs/{id}/stats`, the admin
dashboard's label panel, refreshed every 5 s while a run is open) against the labels it holds.

A fresh, migrated database (a SQLite file, and PostgreSQL where it is reachable); one run with
N queries of two 50-step segments with true rewards, each labelled by one of three
annotators (strict answers mostly, some equal and skip); then `repository.run_stats` timed,
median of `--repeats`, for each N. It prints milliseconds per call and per 1,000 labels.
"""

from __future__ import annotations

import argparse
import random
import statistics
import tempfile
import time
import uuid
from datetime import timedelta
from pathlib import Path

from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from server import repository as repo
from server import schemas
from server.auth import Principal
from server.db import Database, make_engine
from server.migrate import upgrade
from server.models import Assignment, Label, Run, utcnow

POSTGRES_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
SEGMENT = 50


def fill(database: Database, n_labels: int, seed: int = 0) -> int:
    """A run with `n_labels` labelled queries; its id."""
    rng = random.Random(seed)
    with database.session(write=True) as session:
        people = [
            repo.create_annotator(session, name, role)[0]
            for name, role in (("trainer", "trainer"), ("alice", "labeler"), ("bob", "labeler"), ("oracle", "teacher"))
        ]
        session.flush()
        owner = Principal(people[0].id, "trainer", "trainer")
        run = repo.create_run(session, owner, schemas.RunCreate(env="walker_walk", method="duo"), 3)
        session.flush()
        done = 0
        while done < n_labels:
            size = min(1000, n_labels - done)
            queries = [
                schemas.QueryIn(
                    segments=[
                        schemas.SegmentIn(
                            start_step=rng.randrange(10**6),
                            length=SEGMENT,
                            true_rewards=[rng.random() for _ in range(SEGMENT)],
                        )
                        for _ in range(2)
                    ]
                )
                for _ in range(size)
            ]
            batch, _ = repo.create_batch(session, run, schemas.BatchCreate(queries=queries), None)
            now = utcnow()
            picks = []
            for query in batch.queries:
                annotator = rng.choice(people[1:])
                swapped = rng.random() < 0.5
                choice = rng.choices(("left", "right", "equal", "skip"), (45, 45, 7, 3))[0]
                first_shown = "right" if swapped else "left"
                outcome = {"equal": "equal", "skip": "skip"}.get(choice, "first" if choice == first_shown else "second")
                lease = Assignment(
                    query_id=query.id,
                    annotator_id=annotator.id,
                    swapped=swapped,
                    expires_at=now + timedelta(minutes=10),
                    finished_at=now,
                )
                picks.append((query, annotator, swapped, choice, outcome, lease))
                query.status, query.n_labels, query.finished_at = "labeled", 1, now
            session.add_all([pick[-1] for pick in picks])
            session.flush()
            session.add_all(
                [
                    Label(
                        query_id=query.id,
                        run_id=run.id,
                        batch_id=batch.id,
                        annotator_id=annotator.id,
                        assignment_id=lease.id,
                        choice=choice,
                        outcome=outcome,
                        source="scripted" if annotator.role == "teacher" else "human",
                        swapped=swapped,
                        response_ms=rng.randrange(500, 8000),
                    )
                    for query, annotator, swapped, choice, outcome, lease in picks
                ]
            )
            session.flush()
            done += size
        session.commit()
        return run.id


def measure(url: str, sizes: list[int], repeats: int) -> list[tuple[int, float]]:
    print(make_url(url).get_backend_name(), flush=True)
    upgrade(url)
    database = Database(make_engine(url, pool_size=2))
    out = []
    try:
        for n in sizes:
            started = time.perf_counter()
            run_id = fill(database, n, seed=n)
            print(f"  {n:,} labels stored in {time.perf_counter() - started:.0f} s", flush=True)
            with database.session(write=False) as session:
                run = session.get(Run, run_id)
                stats = repo.run_stats(session, run)
                assert stats["labels"] == n, stats["labels"]
                times = []
                for _ in range(repeats):
                    started = time.perf_counter()
                    repo.run_stats(session, run)
                    times.append(time.perf_counter() - started)
                    session.rollback()
            out.append((n, statistics.median(times) * 1000))
    finally:
        database.dispose()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1000,10000", help="labels in the run, comma-separated")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--postgres-url", default=POSTGRES_URL)
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        results["SQLite"] = measure(f"sqlite:///{Path(tmp) / 'stats.sqlite3'}", sizes, args.repeats)
    admin = create_engine(args.postgres_url, isolation_level="AUTOCOMMIT")
    name = f"bench_stats_{uuid.uuid4().hex[:8]}"
    try:
        with admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
    except Exception as exc:  # noqa: BLE001 - PostgreSQL is optional here
        print(f"PostgreSQL skipped: {str(exc).splitlines()[0]}")
    else:
        try:
            url = make_url(args.postgres_url).set(database=name).render_as_string(hide_password=False)
            results["PostgreSQL"] = measure(url, sizes, args.repeats)
        finally:
            with admin.connect() as conn:
                conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()
    print(f"run_stats, median of {args.repeats}")
    print(f"{'backend':<12}{'labels':>8}{'ms':>10}{'ms / 1k labels':>16}")
    for backend, rows in results.items():
        for n, ms in rows:
            print(f"{backend:<12}{n:>8}{ms:>10.1f}{ms / n * 1000:>16.1f}")


if __name__ == "__main__":
    main()
