"""SIGKILL the service in the middle of a stream of labels: every label that got a 201 survives."""

from __future__ import annotations

import threading
import time

import httpx
import pytest

from tests.server.conftest import auth, make_token, read_feed, seed_ready_queries

pytestmark = pytest.mark.slow


def test_acknowledged_labels_survive_sigkill(service_process, database):
    service = service_process.start()
    trainer = make_token(database, "trainer", "trainer")
    labelers = [make_token(database, "teacher", f"t{i}") for i in range(4)]
    with httpx.Client(base_url=service.url, timeout=30) as http:
        run_id, _ = seed_ready_queries(http, trainer, 400)

    acknowledged: dict[int, tuple[int, str]] = {}  # label id -> (query id, outcome)
    lock = threading.Lock()
    stop = threading.Event()

    def stream(token: str) -> None:
        with httpx.Client(base_url=service.url, timeout=5, headers=auth(token)) as client:
            while not stop.is_set():
                try:
                    got = client.get("/api/v1/queries/next", params={"run_id": run_id})
                    if got.status_code != 200:
                        return
                    query_id = got.json()["id"]
                    posted = client.post(f"/api/v1/queries/{query_id}/labels", json={"choice": "left"})
                except httpx.TransportError:
                    return  # the service died under us: what was acknowledged is all that counts
                if posted.status_code == 201:
                    with lock:
                        acknowledged[posted.json()["id"]] = (query_id, posted.json()["outcome"])

    threads = [threading.Thread(target=stream, args=(t,)) for t in labelers]
    for thread in threads:
        thread.start()
    deadline = time.monotonic() + 60
    while len(acknowledged) < 60 and time.monotonic() < deadline:
        time.sleep(0.01)
    service.proc.kill()  # SIGKILL, mid-stream
    service.proc.wait(10)
    stop.set()
    for thread in threads:
        thread.join(10)
    assert len(acknowledged) >= 60

    service.start()  # same database, same media folder
    with httpx.Client(base_url=service.url, timeout=30) as http:
        feed = read_feed(http, trainer, run_id)
    stored = {x["id"]: (x["query_id"], x["outcome"]) for x in feed}
    missing = set(acknowledged) - set(stored)
    assert not missing, f"{len(missing)} acknowledged labels were lost"
    assert all(stored[i] == acknowledged[i] for i in acknowledged)
    assert len({q for q, _ in stored.values()}) == len(stored), "a query was labelled twice"
    # the service goes on labelling after the restart
    with httpx.Client(base_url=service.url, timeout=30, headers=auth(labelers[0])) as client:
        query = client.get("/api/v1/queries/next", params={"run_id": run_id})
        assert query.status_code == 200
        assert client.post(f"/api/v1/queries/{query.json()['id']}/labels", json={"choice": "right"}).status_code == 201
