"""bench-service's CPU accounting: PostgreSQL backends that end during the load still count."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_service  # noqa: E402

POSTMASTER, KEPT, ENDED, BORN = 100, 101, 102, 103


def snapshot(wall, postgres_all, postgres_db, reaped, busy):
    return bench_service.CpuSnapshot(
        wall=wall,
        client=0.0,
        server={},
        postgres_db=postgres_db,
        postgres_all=postgres_all,
        postgres_reaped=reaped,
        system_busy=busy,
        system_total=busy * 2,
        everyone={},
    )


def test_backends_that_end_during_the_load_count_only_their_cpu_since_it_began():
    # at the start: the postmaster (1 s of its own), a backend that stays (1.0 s so far), one that will
    # end (2.0 s so far); 10 s of backends reaped before
    before = snapshot(0.0, {POSTMASTER: 1.0, KEPT: 1.0, ENDED: 2.0}, {KEPT: 1.0, ENDED: 2.0}, 10.0, 1000)
    # at the end: KEPT used 0.5 s more; ENDED ended with 2.4 s in all, BORN (an overflow connection
    # opened and closed meanwhile) with 0.3 s: the postmaster reaped 2.7 s
    after = snapshot(5.0, {POSTMASTER: 1.1, KEPT: 1.5}, {KEPT: 1.5}, 12.7, 2000)
    cpu = bench_service.cpu_delta(before, after)
    assert cpu["postgres_ended_cpu_s"] == pytest.approx(0.7)  # 0.4 of ENDED's, all 0.3 of BORN's
    assert cpu["postgres_bench_db_cpu_s"] == pytest.approx(0.5 + 0.7)
    assert cpu["postgres_all_cpu_s"] == pytest.approx(0.1 + 0.5 + 0.7)


def test_with_no_backend_ending_the_database_share_is_its_live_backends():
    before = snapshot(0.0, {POSTMASTER: 1.0, KEPT: 1.0}, {KEPT: 1.0}, 10.0, 1000)
    after = snapshot(5.0, {POSTMASTER: 1.0, KEPT: 3.0}, {KEPT: 3.0}, 10.0, 2000)
    cpu = bench_service.cpu_delta(before, after)
    assert cpu["postgres_ended_cpu_s"] == 0.0
    assert cpu["postgres_bench_db_cpu_s"] == pytest.approx(2.0)
