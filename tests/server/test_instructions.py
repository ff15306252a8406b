"""A run's labelling instructions (issue 40): made with the run, edited by an admin (one version
on each time), handed out with each pair, recorded on each label and in the export. Both databases."""

from __future__ import annotations

import json

import pytest

from server.schemas import MAX_INSTRUCTIONS_CHARS
from tests.server.conftest import auth

TEXT = "Prefer the walker that moves **forward**, stays *upright* and keeps a steady pace."


def _put(api, run_id: int, text: str, token: str | None = None, **extra):
    body = {"instructions": text, **extra}
    return api.client.put(f"/api/v1/runs/{run_id}/instructions", json=body, headers=auth(token or api.admin))


def _run(api, run_id: int) -> dict:
    return api.client.get(f"/api/v1/runs/{run_id}", headers=auth(api.admin)).json()


def _export(api, run_id: int) -> list[dict]:
    response = api.client.get(f"/api/v1/runs/{run_id}/export", headers=auth(api.admin))
    assert response.status_code == 200, response.text
    return [json.loads(line) for line in response.text.splitlines()]


def test_a_run_made_with_instructions_has_version_1_and_next_carries_them(api):
    run = api.create_run(instructions=TEXT)
    assert (run["instructions"], run["instructions_version"]) == (TEXT, 1)
    api.ready_batch(run["id"], 1)
    pair = api.next(api.labeler).json()
    assert (pair["instructions"], pair["instructions_version"]) == (TEXT, 1)
    again = api.next(api.labeler).json()  # the held lease, the same way
    assert (again["id"], again["instructions"], again["instructions_version"]) == (pair["id"], TEXT, 1)


def test_a_run_without_instructions_is_at_version_0(api):
    run = api.create_run()
    assert (run["instructions"], run["instructions_version"]) == (None, 0)
    query_id = api.ready_batch(run["id"], 1)["queries"][0]["id"]
    pair = api.next(api.labeler).json()
    assert (pair["instructions"], pair["instructions_version"]) == (None, 0)
    label = api.label(api.labeler, query_id, "left")
    assert label.status_code == 201 and label.json()["instructions_version"] == 0


def test_an_admin_edit_moves_the_version_on_and_the_labels_record_theirs(api):
    run = api.create_run(instructions=TEXT)
    first, second, third = (q["id"] for q in api.ready_batch(run["id"], 3)["queries"])
    shown = api.next(api.labeler).json()
    assert shown["id"] == first and shown["instructions_version"] == 1

    edited = _put(api, run["id"], "Prefer the walker that moves **backwards**.")
    assert edited.status_code == 200, edited.text
    assert edited.json() == {
        "run_id": run["id"],
        "instructions": "Prefer the walker that moves **backwards**.",
        "version": 2,
    }
    assert _run(api, run["id"])["instructions_version"] == 2

    # the page that showed version 1 sends it: the label records what the person was shown
    old = api.label(api.labeler, first, "left", instructions_version=1)
    assert old.status_code == 201 and old.json()["instructions_version"] == 1
    pair = api.next(api.labeler).json()
    assert pair["id"] == second and pair["instructions_version"] == 2 and "backwards" in pair["instructions"]
    new = api.label(api.labeler, second, "right", instructions_version=2)
    assert new.json()["instructions_version"] == 2
    # a scripted caller sends none: the run's current version
    assert api.next(api.teacher).json()["id"] == third
    assert api.label(api.teacher, third, "equal").json()["instructions_version"] == 2

    feed = api.client.get(f"/api/v1/runs/{run['id']}/labels", headers=auth(api.trainer)).json()["labels"]
    assert [x["instructions_version"] for x in feed] == [1, 2, 2]
    lines = _export(api, run["id"])
    assert lines[0]["type"] == "run" and lines[0]["instructions_version"] == 2
    assert "backwards" in lines[0]["instructions"]
    versions = {q["id"]: [x["instructions_version"] for x in q["labels"]] for q in lines[1:]}
    assert versions == {first: [1], second: [2], third: [2]}


def test_every_version_is_kept_and_the_export_reads_a_labels_text_back(api):
    run = api.create_run(instructions=TEXT)
    first, second = (q["id"] for q in api.ready_batch(run["id"], 2)["queries"])
    api.next(api.labeler)
    assert api.label(api.labeler, first, "left").json()["instructions_version"] == 1
    assert _put(api, run["id"], "Prefer the walker that moves **backwards**.", version=1).status_code == 200
    assert _put(api, run["id"], "Prefer the walker that **hops**.", version=2).status_code == 200
    api.next(api.labeler)
    assert api.label(api.labeler, second, "right").json()["instructions_version"] == 3

    history = api.client.get(f"/api/v1/runs/{run['id']}/instructions", headers=auth(api.trainer))
    assert history.status_code == 200, history.text
    body = history.json()
    assert (body["run_id"], body["version"], body["instructions"]) == (run["id"], 3, "Prefer the walker that **hops**.")
    versions = body["versions"]
    assert [v["version"] for v in versions] == [1, 2, 3]
    assert versions[0]["instructions"] == TEXT and versions[0]["author_id"] is None  # made with the run
    assert "backwards" in versions[1]["instructions"] and "hops" in versions[2]["instructions"]
    admin_id = api.client.get("/api/v1/me", headers=auth(api.admin)).json()["id"]
    assert {v["author_id"] for v in versions[1:]} == {admin_id}
    assert all(v["created_at"] for v in versions)

    lines = _export(api, run["id"])
    texts = {v["version"]: v["instructions"] for v in lines[0]["instructions_history"]}
    assert lines[0]["instructions_history"] == versions
    shown = {q["id"]: texts[q["labels"][0]["instructions_version"]] for q in lines[1:]}
    assert shown == {first: TEXT, second: "Prefer the walker that **hops**."}


def test_a_stale_or_refused_edit_keeps_no_version(api):
    run = api.create_run(instructions=TEXT)
    assert _put(api, run["id"], "Second.", version=1).status_code == 200
    assert _put(api, run["id"], "Third.", version=1).status_code == 409
    assert _put(api, run["id"], "<b>Third</b>").status_code == 422
    body = api.client.get(f"/api/v1/runs/{run['id']}/instructions", headers=auth(api.admin)).json()
    assert [(v["version"], v["instructions"]) for v in body["versions"]] == [(1, TEXT), (2, "Second.")]
    bare = api.create_run()
    empty = api.client.get(f"/api/v1/runs/{bare['id']}/instructions", headers=auth(api.admin)).json()
    assert (empty["version"], empty["instructions"], empty["versions"]) == (0, None, [])
    assert api.client.get(f"/api/v1/runs/{run['id']}/instructions", headers=auth(api.labeler)).status_code == 403
    assert api.client.get("/api/v1/runs/999999/instructions", headers=auth(api.admin)).status_code == 404


def test_a_label_may_not_claim_a_version_the_run_has_not_reached(api):
    run = api.create_run(instructions=TEXT)
    query_id = api.ready_batch(run["id"], 1)["queries"][0]["id"]
    api.next(api.labeler)
    before = api.counts()
    refused = api.label(api.labeler, query_id, "left", instructions_version=2)
    assert refused.status_code == 422 and "version 1" in refused.json()["detail"]
    assert api.counts() == before
    assert api.label(api.labeler, query_id, "left", instructions_version=1).status_code == 201


def test_an_edit_that_names_a_stale_version_is_a_409(api):
    run = api.create_run(instructions=TEXT)
    assert _put(api, run["id"], "Second.", version=1).json()["version"] == 2
    stale = _put(api, run["id"], "Third.", version=1)
    assert stale.status_code == 409 and "version 2" in stale.json()["detail"]
    after = _run(api, run["id"])
    assert (after["instructions"], after["instructions_version"]) == ("Second.", 2)
    # a run made with none takes its first edit at version 0 -> 1
    bare = api.create_run()
    assert _put(api, bare["id"], TEXT, version=0).json()["version"] == 1


def test_only_an_admin_edits_instructions(api):
    run = api.create_run(instructions=TEXT)
    for token in (api.trainer, api.labeler, api.teacher):
        assert _put(api, run["id"], "Other.", token).status_code == 403
    assert _put(api, 999_999, "Other.").status_code == 404
    assert _run(api, run["id"])["instructions_version"] == 1


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("", "must not be empty"),
        ("   \n\t ", "must not be empty"),
        ("x" * (MAX_INSTRUCTIONS_CHARS + 1), "too long"),
        ("Prefer <script>alert(1)</script> the walker", "Markdown without HTML"),
        ("Prefer the <b>upright</b> walker", "Markdown without HTML"),
        ("an image: <img src=x onerror=alert(1)>", "Markdown without HTML"),
        ("a comment <!-- hidden -->", "Markdown without HTML"),
        ("a closing tag </div>", "Markdown without HTML"),
        ("bell \x07 ring", "control characters"),
    ],
)
def test_bad_instructions_are_a_422_that_changes_nothing(api, text, says):
    run = api.create_run(instructions=TEXT)
    before = api.counts()
    edited = _put(api, run["id"], text)
    assert edited.status_code == 422 and says in json.dumps(edited.json()["detail"]), edited.text
    made = api.client.post(
        "/api/v1/runs", json={"env": "walker_walk", "method": "duo", "instructions": text}, headers=auth(api.trainer)
    )
    assert made.status_code == 422 and says in json.dumps(made.json()["detail"])
    assert api.counts() == before
    after = _run(api, run["id"])
    assert (after["instructions"], after["instructions_version"]) == (TEXT, 1)


def test_markdown_that_is_not_html_is_kept_as_given(api):
    text = (
        "Prefer:\n\n- the walker **upright**\n- a pace `steady`, a < b and 3 > 2\n\n"
        "See [the paper](https://arxiv.org/abs/2106.05091).\n" + "y" * 9_000
    )
    assert len(text) <= MAX_INSTRUCTIONS_CHARS
    run = api.create_run(instructions=text)
    assert _run(api, run["id"])["instructions"] == text
