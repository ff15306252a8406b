"""The hot path (server/hotpath.py) answers plainly well-formed `next` and `label` requests itself,
and hands everything else to the FastAPI routes, whose answers are then exactly as before."""

from __future__ import annotations

import pytest
from fastapi.routing import APIRoute

from server.routes import queries
from tests.server.conftest import auth


@pytest.fixture
def route_calls(monkeypatch):
    """How many requests the FastAPI routes of `next` and `label` handled (their `handle`, wrapped)."""
    calls = {"next": 0, "label": 0}
    for route in queries.router.routes:  # (the app dispatches to its included routers' own routes)
        if isinstance(route, APIRoute) and route.path in ("/api/v1/queries/next", "/api/v1/queries/{query_id}/labels"):
            name = "next" if route.path.endswith("next") else "label"

            async def counted(scope, receive, send, _handle=route.handle, _name=name):
                calls[_name] += 1
                await _handle(scope, receive, send)

            monkeypatch.setattr(route, "handle", counted)
    return calls


def test_well_formed_requests_take_the_hot_path_and_the_rest_the_routes(api, route_calls):
    run = api.create_run()
    batch = api.ready_batch(run["id"], 4)
    ids = [q["id"] for q in batch["queries"]]

    first = api.next(api.teacher, run_id=run["id"])
    assert first.status_code == 200 and first.json()["id"] == ids[0]
    assert api.label(api.teacher, ids[0], "left", response_ms=900).status_code == 201
    assert route_calls == {"next": 0, "label": 0}  # both answered by the hot path

    # a parameter the route does not take: the route answers (and ignores it), the same way
    second = api.client.get("/api/v1/queries/next", params={"run_id": run["id"], "page": 2}, headers=auth(api.teacher))
    assert second.status_code == 200 and second.json()["id"] == ids[1]
    assert route_calls["next"] == 1
    # a body with a field the model refuses, then one with a charset: the route's 422, then the hot path
    refused = api.client.post(
        f"/api/v1/queries/{ids[1]}/labels", json={"choice": "left", "colour": "red"}, headers=auth(api.teacher)
    )
    assert refused.status_code == 422 and refused.json()["detail"][0]["loc"] == ["body", "colour"]
    assert route_calls["label"] == 1
    posted = api.client.post(
        f"/api/v1/queries/{ids[1]}/labels",
        content=b'{"choice": "right"}',
        headers={**auth(api.teacher), "Content-Type": "application/json; charset=utf-8"},
    )
    assert posted.status_code == 201 and posted.json()["outcome"] in ("first", "second")
    assert route_calls["label"] == 1

    # errors from the work are the app's handlers' answers, from either path
    again = api.label(api.teacher, ids[1], "left")
    assert again.status_code == 409 and "already labeled" in again.json()["detail"]
    missing = api.next(api.teacher, run_id=run["id"] + 100)
    assert missing.status_code == 404 and missing.json() == {"detail": f"run {run['id'] + 100} does not exist"}
    # an unknown token and a role the route refuses: the route's 401 and 403
    assert api.next("rlhf_not-a-token").status_code == 401
    trainer = api.next(api.trainer)
    assert trainer.status_code == 403 and "may not do this" in trainer.json()["detail"]
    assert route_calls == {"next": 3, "label": 1}

    # what was labelled through either path is stored once each
    listed = api.client.get(f"/api/v1/batches/{batch['id']}", headers=auth(api.admin)).json()
    assert [q["n_labels"] for q in listed["queries"]] == [1, 1, 0, 0]
    for query_id in ids[2:]:  # an exclude list and the drained queue
        shown = api.next(api.teacher, run_id=run["id"], exclude=[ids[0]])
        assert shown.json()["id"] == query_id
        assert api.label(api.teacher, query_id, "equal").status_code == 201
    assert api.next(api.teacher, run_id=run["id"]).status_code == 204
    assert route_calls == {"next": 3, "label": 1}
