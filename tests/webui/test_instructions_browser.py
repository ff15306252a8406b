"""A run's labelling instructions in the browser (issue 40): above the pair in full the first
time, folded on the next pair and after a reload, unfolded again by a new version; an attempt at
HTML is shown as text; the dashboard shows them and an admin edits them there. The fixtures are
test_browser.py's (one service, real videos, Debian's Chromium)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from playwright.sync_api import expect

from tests.webui import test_browser as base
from tests.webui.test_browser import CHROMIUM, LENGTH, SIZE, log_in, shown

# test_browser.py's fixtures, by name: one service with real videos, Debian's Chromium
browser, clips, page, world = base.browser, base.clips, base.page, base.world

pytestmark = [
    pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed (scripts/setup.sh)"),
    pytest.mark.xdist_group("webui"),
]

TEXT = (
    "Prefer the walker that moves **forward** and stays *upright*.\n\n"
    "- a `steady` pace\n- no falling\n\n"
    "See [the paper](https://arxiv.org/abs/2106.05091), not [this](javascript:alert(1)); &lt;b&gt; stays text."
)
FOLDED = "() => !document.getElementById('instructions').open"
UNFOLDED = "() => document.getElementById('instructions').open"


def run_with_instructions(world, clips: list[bytes], n: int = 4) -> dict:
    """A second run, made with instructions, with `n` ready pairs of real videos."""
    with world.http(world.trainer) as http:
        run = http.post(
            "/api/v1/runs", json={"env": "walker_walk", "method": "duo", "name": "told-run", "instructions": TEXT}
        ).json()
        segment = {"length": LENGTH}
        video = {"width": SIZE, "height": SIZE, "fps": 30, "frames": LENGTH}
        queries = [
            {"segments": [{**segment, "start_step": 100 * i}, {**segment, "start_step": 100 * i + 50}], "video": video}
            for i in range(n)
        ]
        batch = http.post(f"/api/v1/runs/{run['id']}/batches", json={"queries": queries}).json()
        for q, (first, second) in zip(batch["queries"], zip(clips[::2], clips[1::2])):
            for side, data in (("left", first), ("right", second)):
                put = http.put(
                    f"/api/v1/queries/{q['id']}/videos/{side}", content=data, headers={"Content-Type": "video/mp4"}
                )
                assert put.status_code == 200
    return run


def labels_of(world, run_id: int, count: int) -> list[dict]:
    with world.http(world.admin) as http:
        for _ in range(100):
            labels = http.get(f"/api/v1/runs/{run_id}/labels").json()["labels"]
            if len(labels) >= count:
                return labels
            time.sleep(0.1)
    raise AssertionError(f"run {run_id} has {len(labels)} labels, not {count}")


def test_the_labelling_page_shows_the_runs_instructions_then_folds_them(world, page, clips):
    run = run_with_instructions(world, clips)
    log_in(page, f"{world.service.url}/?run={run['id']}&undo_ms=200", world.labeler)
    page.wait_for_selector("body[data-ready=true]")
    first, _ = shown(page)
    panel = page.locator("#instructions")
    assert panel.is_visible() and page.evaluate(UNFOLDED)  # the first time: in full
    text = page.locator("#instructions-text")
    assert text.locator("strong").inner_text() == "forward" and text.locator("em").inner_text() == "upright"
    assert text.locator("li").all_inner_texts() == ["a steady pace", "no falling"]
    assert text.locator("code").inner_text() == "steady"
    links = text.locator("a")
    assert links.count() == 1 and links.get_attribute("href") == "https://arxiv.org/abs/2106.05091"
    assert "[this](javascript:alert(1))" in text.inner_text() and "&lt;b&gt; stays text" in text.inner_text()
    assert "(version 1)" in page.inner_text("#instructions summary")

    page.keyboard.press("ArrowLeft")
    page.wait_for_function(f"() => document.getElementById('pair').dataset.queryId !== '{first}'")
    assert panel.is_visible() and page.evaluate(FOLDED)  # the next pair: folded, one click away
    page.click("#instructions summary")
    page.wait_for_function(UNFOLDED)
    page.reload()  # this browser has seen version 1: folded after a reload too
    page.wait_for_selector("body[data-ready=true]")
    page.wait_for_function("() => !document.getElementById('instructions').hidden")
    assert page.evaluate(FOLDED)

    # an admin edits them: the next pair shows version 2 in full, and each label has its version
    with world.http(world.admin) as http:
        put = http.put(f"/api/v1/runs/{run['id']}/instructions", json={"instructions": "Prefer **backwards**."})
        assert put.json()["version"] == 2
    second, _ = shown(page)
    page.keyboard.press("ArrowRight")  # answered under version 1 (on screen before the edit)
    page.wait_for_function(f"() => document.getElementById('pair').dataset.queryId !== '{second}'")
    page.wait_for_function(UNFOLDED)
    assert page.inner_text("#instructions-text strong") == "backwards"
    assert "(version 2)" in page.inner_text("#instructions summary")
    third, _ = shown(page)
    page.keyboard.press("ArrowLeft")
    labels = labels_of(world, run["id"], 3)
    assert {x["query_id"]: x["instructions_version"] for x in labels} == {first: 1, second: 1, third: 2}


def test_instructions_that_hold_html_are_shown_as_text(world, page, clips):
    """The service refuses HTML in instructions (a 422), and the page does not rely on it: raw
    HTML in `next`'s answer (here put there by the browser) is escaped, shown as text."""
    run = run_with_instructions(world, clips)
    with world.http(world.admin) as http:
        refused = http.put(f"/api/v1/runs/{run['id']}/instructions", json={"instructions": "<b>bold</b>"})
        assert refused.status_code == 422 and "Markdown without HTML" in refused.text
    attack = '<img src=x onerror="window.pwned=1"><script>window.pwned=2</script> **still bold**'

    def rewrite(route):
        response = route.fetch()
        if response.status != 200:
            route.fulfill(response=response)
            return
        body = response.json()
        body["instructions"], body["instructions_version"] = attack, 7
        route.fulfill(response=response, body=json.dumps(body))

    page.route("**/api/v1/queries/next*", rewrite)
    log_in(page, f"{world.service.url}/?run={run['id']}", world.labeler)
    page.wait_for_selector("body[data-ready=true]")
    shown(page)
    page.wait_for_function(UNFOLDED)
    text = page.locator("#instructions-text")
    assert text.locator("img, script").count() == 0
    assert '<img src=x onerror="window.pwned=1"><script>window.pwned=2</script>' in text.inner_text()
    assert text.locator("strong").inner_text() == "still bold"
    assert page.evaluate("window.pwned") is None


def test_the_dashboard_shows_the_instructions_and_an_admin_edits_them(world, page, clips):
    run = run_with_instructions(world, clips, n=1)
    log_in(page, f"{world.service.url}/admin#run/{run['id']}", world.admin)
    page.wait_for_selector("#run-instructions strong")
    assert page.inner_text("#run-instructions strong") == "forward"
    assert "(version 1)" in page.inner_text("#instructions-version")
    page.click("#instructions-edit summary")
    # the box is filled by the details' toggle event, which comes after the click: wait for it
    expect(page.locator("#instructions-input")).to_have_value(TEXT)
    # refused: HTML, with the service's reason, and nothing changes
    page.fill("#instructions-input", "Prefer the <b>upright</b> one.")
    page.click("#instructions-form button[type=submit]")
    page.wait_for_selector("#instructions-error:has-text('Markdown without HTML')")
    page.fill("#instructions-input", "Prefer the walker that *waves* its leg.")
    page.click("#instructions-form button[type=submit]")
    page.wait_for_selector("#run-instructions em:has-text('waves')")
    assert "(version 2)" in page.inner_text("#instructions-version")
    # the version the first labels were given under is still there to read, rendered the same way
    page.click("#instructions-history summary")
    earlier = page.locator("#instructions-versions > li")
    expect(earlier).to_have_count(1)
    assert "version 1" in earlier.first.inner_text()
    assert earlier.first.locator("strong").inner_text() == "forward"
    with world.http(world.admin) as http:
        got = http.get(f"/api/v1/runs/{run['id']}").json()
    assert (got["instructions"], got["instructions_version"]) == ("Prefer the walker that *waves* its leg.", 2)
    # an edit from a page that still shows version 2, after someone else made version 3: a 409
    with world.http(world.admin) as http:
        assert http.put(f"/api/v1/runs/{run['id']}/instructions", json={"instructions": "Three."}).status_code == 200
    page.click("#instructions-edit summary")  # (closed by the save; reopened: it starts from what it shows)
    page.evaluate("document.getElementById('instructions-input').dataset.base = '2'")
    page.fill("#instructions-input", "Four.")
    page.click("#instructions-form button[type=submit]")
    page.wait_for_selector("#instructions-error:has-text('someone edited them meanwhile')")
