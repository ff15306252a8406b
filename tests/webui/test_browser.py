"""The web UI in a real browser: Debian's Chromium driven by Playwright, against a real service
process with real MuJoCo videos. Screenshots go to test-artifacts/."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import ROOT, ServiceProcess, free_port, fresh_database_url
from tests.e2e.test_system import token
from trainer.envs import random_rollout_states
from trainer.render import SegmentRenderer, VideoSpec, encode_mp4

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARTIFACTS = ROOT / "test-artifacts"
SIZE, LENGTH, QUERIES = 128, 30, 16
pytestmark = [
    pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed (scripts/setup.sh)"),
    # on one xdist worker: the module's videos and browser are made once, not once per worker
    pytest.mark.xdist_group("webui"),
]


@pytest.fixture(scope="module")
def clips() -> list[bytes]:
    """Real videos of walker_walk segments, two per query."""
    states = random_rollout_states("walker_walk", LENGTH * 2 * QUERIES)
    with SegmentRenderer("walker_walk", VideoSpec(SIZE, SIZE)) as renderer:
        return [
            encode_mp4(renderer.frames(np.array(states[i : i + LENGTH])), renderer.fps)
            for i in range(0, len(states), LENGTH)
        ]


class World:
    def __init__(self, request, tmp_path: Path, clips: list[bytes]) -> None:
        url = fresh_database_url(request, "sqlite", tmp_path)
        self.service = ServiceProcess(url, tmp_path / "media", free_port(), tmp_path / "service.log").start()
        self.admin = token(url, "admin", "root")
        self.trainer = token(url, "trainer", "trainer")
        self.labeler = token(url, "labeler", "alice")
        http = self.http(self.trainer)
        self.run = http.post(
            "/api/v1/runs",
            json={"env": "walker_walk", "method": "duo", "name": "browser-run", "config": {"budget": 40}},
        ).json()
        queries = []
        for i in range(QUERIES):  # the first segment always has the larger true return
            queries.append(
                {
                    "segments": [
                        {"start_step": 1000 * i, "length": LENGTH, "true_rewards": [1.0] * LENGTH},
                        {"start_step": 1000 * i + 500, "length": LENGTH, "true_rewards": [0.0] * LENGTH},
                    ],
                    "selection": {"scheme": "duo", "interval_length": 0.1 * i, "cluster": i % 3, "k": 3},
                    "video": {"width": SIZE, "height": SIZE, "fps": 30, "frames": LENGTH},
                }
            )
        self.batch = http.post(f"/api/v1/runs/{self.run['id']}/batches", json={"queries": queries}).json()
        for q, (first, second) in zip(self.batch["queries"], zip(clips[::2], clips[1::2])):
            for side, data in (("left", first), ("right", second)):
                assert (
                    http.put(
                        f"/api/v1/queries/{q['id']}/videos/{side}", content=data, headers={"Content-Type": "video/mp4"}
                    ).status_code
                    == 200
                )
        for step, value in ((0, 20.0), (5000, 80.0), (10000, 150.0)):
            http.post(
                f"/api/v1/runs/{self.run['id']}/metrics",
                json={
                    "step": step,
                    "values": {
                        "eval_return": value,
                        "reward_accuracy": 0.5 + step / 40000,
                        **({"onpolicy_accuracy": 0.6} if step else {}),
                    },
                },
            )
        self.first_start = {q["id"]: q["segments"][0]["start_step"] for q in self.batch["queries"]}

    def http(self, bearer: str) -> httpx.Client:
        return httpx.Client(base_url=self.service.url, headers={"Authorization": f"Bearer {bearer}"}, timeout=30)

    def label_of(self, query_id: int, timeout_s: float = 10.0) -> dict | None:
        deadline = time.monotonic() + timeout_s
        with self.http(self.admin) as http:
            while True:
                batch = http.get(f"/api/v1/batches/{self.batch['id']}").json()
                labels = next(q["labels"] for q in batch["queries"] if q["id"] == query_id)
                if labels or time.monotonic() > deadline:
                    return labels[0] if labels else None
                time.sleep(0.1)


@pytest.fixture
def world(request, tmp_path, clips):
    w = World(request, tmp_path, clips)
    yield w
    w.service.stop()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=CHROMIUM,
            args=[
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--no-first-run",
                "--autoplay-policy=no-user-gesture-required",
            ],
        )
        yield b
        b.close()


@pytest.fixture
def page(browser):
    context = browser.new_context(viewport={"width": 1280, "height": 860})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    yield page
    context.close()
    assert not errors, f"errors in the page: {errors}"


def log_in(page, url: str, secret: str) -> None:
    page.goto(url)
    page.fill("#token", secret)
    page.click("#login-form button[type=submit]")


BOTH_PLAY = """() => ['left', 'right'].every(id => { const v = document.getElementById(id);
  return v.readyState >= 2 && v.duration > 0.5 && v.videoWidth === %d && !v.paused; })""".replace("%d", str(SIZE))


def shown(page) -> tuple[int, int]:
    """(query id, start step of the left segment) of the pair on screen."""
    page.wait_for_function("() => document.getElementById('pair').dataset.queryId")
    pair = page.locator("#pair")
    return int(pair.get_attribute("data-query-id")), int(pair.get_attribute("data-left-start"))


def expected_outcome(world: World, query_id: int, left_start: int, choice: str) -> str:
    left_is_first = left_start == world.first_start[query_id]
    if choice in ("equal", "skip"):
        return choice
    return "first" if (choice == "left") == left_is_first else "second"


def test_labelling_page(world, page):
    ARTIFACTS.mkdir(exist_ok=True)
    page.goto(f"{world.service.url}/?undo_ms=300")
    page.fill("#token", "rlhf_not-a-token")
    page.click("#login-form button[type=submit]")
    page.wait_for_selector("#login-error:has-text('not valid')")
    page.fill("#token", world.labeler)
    page.click("#login-form button[type=submit]")
    page.wait_for_selector("body[data-ready=true]")
    page.wait_for_function(BOTH_PLAY, timeout=15000)  # both videos load and play
    t0 = page.evaluate("document.getElementById('left').currentTime")
    page.wait_for_timeout(400)
    assert page.evaluate("document.getElementById('left').currentTime") != t0  # time moves
    page.wait_for_selector("#status:has-text('waiting in the queue')")  # filled in by its own request
    # the pair on screen is counted as the labeller's own, not as "0 waiting" beside it
    page.wait_for_selector("#status:has-text('this pair on screen')")
    page.screenshot(path=str(ARTIFACTS / "label-page.png"))

    # keyboard and click answers, stored with the canonical outcome whichever side was shown where
    seen_swapped, seen_straight, done = False, False, set()
    ways = ["ArrowLeft", "click-right", "ArrowRight", "click-left"] * 3  # each lease's side order is a coin flip:
    for attempt, how in enumerate(ways):  # seeing both orders within 12 answers fails once in 2,000 runs
        query_id, left_start = shown(page)
        page.wait_for_function(BOTH_PLAY, timeout=15000)
        choice = "left" if how.endswith("Left") or how == "click-left" else "right"
        if how.startswith("click"):
            page.click(f"#answer-{choice}")
        else:
            page.keyboard.press(how)
        label = world.label_of(query_id)
        assert label is not None, f"no label stored for query {query_id}"
        assert label["choice"] == choice and label["outcome"] == expected_outcome(world, query_id, left_start, choice)
        assert label["swapped"] == (left_start != world.first_start[query_id])
        seen_swapped |= label["swapped"]
        seen_straight |= not label["swapped"]
        done.add(query_id)
        page.wait_for_function(f"() => document.getElementById('pair').dataset.queryId !== '{query_id}'")
        if seen_swapped and seen_straight and attempt >= 1:
            break
    assert seen_swapped and seen_straight, "the service never swapped (or always swapped) the sides"
    page.wait_for_selector(f"#status:has-text('You labelled {len(done)} in this sitting')")

    # undo: within the window the same pair comes back and nothing is stored
    page.goto(f"{world.service.url}/?undo_ms=3000")
    page.wait_for_selector("body[data-ready=true]")
    query_id, left_start = shown(page)
    page.keyboard.press("ArrowRight")
    page.wait_for_function(f"() => document.getElementById('pair').dataset.queryId !== '{query_id}'")
    page.keyboard.press("u")
    page.wait_for_function(f"() => document.getElementById('pair').dataset.queryId === '{query_id}'")
    page.wait_for_timeout(3500)
    assert world.label_of(query_id, timeout_s=0) is None
    page.keyboard.press("=")  # equal, this time kept
    assert world.label_of(query_id, timeout_s=10)["outcome"] == "equal"
    # space pauses both
    page.wait_for_function(BOTH_PLAY, timeout=15000)
    page.keyboard.press(" ")
    page.wait_for_function("() => document.getElementById('left').paused && document.getElementById('right').paused")


def outbox_of(world, secret: str) -> str:
    """The localStorage key of an annotator's outbox."""
    with world.http(secret) as http:
        return f"rlhf.outbox.{http.get('/api/v1/me').json()['id']}"


def test_an_answer_survives_the_service_going_down(world, page):
    key = outbox_of(world, world.labeler)
    log_in(page, f"{world.service.url}/?undo_ms=200", world.labeler)
    page.wait_for_selector("body[data-ready=true]")
    query_id, left_start = shown(page)
    page.wait_for_function(BOTH_PLAY, timeout=15000)
    world.service.kill()
    page.keyboard.press("ArrowLeft")
    page.wait_for_selector('#banner:has-text("Can\'t reach the labeling service")', timeout=10000)
    # the answer waits in the outbox (localStorage: it would survive a reload) until the service is back
    page.wait_for_function(
        f"() => JSON.parse(localStorage.getItem('{key}') || '[]')"
        f".some(a => a.query_id === {query_id} && a.choice === 'left')",
        timeout=10000,
    )
    page.wait_for_selector("#status:has-text('1 answer(s) not yet sent')", timeout=10000)
    world.service.start()
    label = world.label_of(query_id, timeout_s=30)
    assert label is not None and label["outcome"] == expected_outcome(world, query_id, left_start, "left")
    page.wait_for_function(f"() => JSON.parse(localStorage.getItem('{key}') || '[]').length === 0", timeout=30000)


def test_an_unsent_answer_is_only_ever_sent_as_the_person_who_gave_it(world, page):
    bob = token(world.service.database_url, "labeler", "bob")
    with world.http(world.labeler) as http:  # alice holds a pair and answered it on this browser, unsent
        query = http.get("/api/v1/queries/next").json()
    alice_key = outbox_of(world, world.labeler)
    page.goto(f"{world.service.url}/")
    page.evaluate(
        f"localStorage.setItem('{alice_key}', JSON.stringify([{{query_id: {query['id']}, choice: 'left', response_ms: 900}}]))"
    )
    log_in(page, f"{world.service.url}/", bob)  # bob logs in on the same browser
    page.wait_for_selector("body[data-ready=true]")
    assert world.label_of(query["id"], timeout_s=2) is None  # not sent as bob
    assert "not yet sent" not in page.inner_text("#status")  # bob has nothing pending
    page.click("#logout")
    page.wait_for_selector("#login:not([hidden])")
    log_in(page, f"{world.service.url}/", world.labeler)
    label = world.label_of(query["id"], timeout_s=15)  # alice is back: her answer goes, as hers
    assert label is not None and label["annotator"] == "alice" and label["choice"] == "left"
    page.wait_for_function(f"() => JSON.parse(localStorage.getItem('{alice_key}') || '[]').length === 0", timeout=10000)


def test_a_run_id_in_the_address_is_only_ever_a_number(world, page):
    log_in(page, f"{world.service.url}/?run=1%22%3E%3Cimg%20src%3Dx%20onerror%3Dwindow.hacked%3D1%3E", world.labeler)
    page.wait_for_selector("body[data-ready=true]")
    page.wait_for_function("() => document.getElementById('run').options.length >= 2")
    assert page.locator("#run img").count() == 0 and page.evaluate("window.hacked") is None
    assert page.eval_on_selector("#run", "s => s.value") == ""  # any run


def test_phone_width_keeps_every_control_on_screen(world, browser):
    context = browser.new_context(viewport={"width": 390, "height": 844}, is_mobile=True, has_touch=True)
    page = context.new_page()
    log_in(page, f"{world.service.url}/", world.labeler)
    page.wait_for_selector("body[data-ready=true]")
    page.wait_for_function(BOTH_PLAY, timeout=15000)
    for selector in ("#left", "#right", "#answer-left", "#answer-right", "#answer-equal", "#answer-skip", "#undo"):
        box = page.locator(selector).bounding_box()
        assert box and box["x"] >= 0 and box["x"] + box["width"] <= 391, selector
    for selector in ("#answer-left", "#answer-right", "#answer-equal", "#answer-skip", "#undo", "#play", "#speed"):
        assert page.locator(selector).get_attribute("aria-label"), f"{selector} has no accessible name"
    boxes = [page.locator(s).bounding_box() for s in ("#answer-left", "#answer-equal", "#answer-right")]
    assert boxes[0]["x"] < boxes[1]["x"] < boxes[2]["x"] and len({round(b["y"]) for b in boxes}) == 1  # one row
    page.focus("#answer-left")  # Tab follows what is seen: left, equal, right, then skip on the next row
    order = ["answer-left"] + [
        page.keyboard.press("Tab") or page.evaluate("document.activeElement.id") for _ in range(3)
    ]
    assert order == ["answer-left", "answer-equal", "answer-right", "answer-skip"]
    skip = page.locator("#answer-skip").bounding_box()
    assert skip["y"] > boxes[0]["y"] and skip["x"] < boxes[1]["x"]
    page.screenshot(path=str(ARTIFACTS / "label-phone.png"), full_page=True)
    context.close()


def test_dashboard(world, page):
    with world.http(world.labeler) as http:  # one label, for the distribution and annotator table
        query = http.get("/api/v1/queries/next").json()
        http.post(f"/api/v1/queries/{query['id']}/labels", json={"choice": "left", "response_ms": 1200})
    log_in(page, f"{world.service.url}/admin", world.labeler)
    page.wait_for_selector("#login-error:has-text('is a labeler token; this page needs an admin token')")
    page.fill("#token", world.admin)
    page.click("#login-form button[type=submit]")
    page.wait_for_selector("text=browser-run")
    assert f"{QUERIES} / 40" in page.inner_text("#view")  # queries asked of the budget
    page.click("text=browser-run")
    page.wait_for_selector(".batch-progress")
    assert page.inner_text(".batch-progress") == f"1 / {QUERIES}"
    assert "Invalid" not in page.inner_text("#view")
    page.wait_for_function("() => Chart.getChart('chart-return')?.data.datasets[0].data.length === 3")
    accuracy = page.evaluate("Chart.getChart('chart-accuracy').data.datasets.map(d => [d.label, d.data.length])")
    assert accuracy == [["on-policy pairs (true reward)", 2], ["its own training labels", 3]]
    assert page.evaluate("Chart.getChart('chart-choices').data.datasets[0].data") == [1, 0, 0, 0]
    assert page.evaluate("Chart.getChart('chart-sessions').data.datasets[0].data") == [QUERIES]  # one session of 16
    people = page.inner_text("#people")
    assert "alice" in people and "1.2 s" in people and "100% left" in people
    page.screenshot(path=str(ARTIFACTS / "dashboard-run.png"), full_page=True)
    page.click(".batch-progress")
    page.wait_for_selector(".query video")
    assert page.locator(".query").count() == QUERIES
    assert "interval length" in page.inner_text(".queries") and "cluster" in page.inner_text(".queries")
    page.wait_for_function(
        "() => [...document.querySelectorAll('.query video')].slice(0, 2).every(v => v.readyState >= 2)"
    )
    page.screenshot(path=str(ARTIFACTS / "dashboard-batch.png"), full_page=True)
    page.goto(f"{world.service.url}/admin#tokens")
    page.fill("#new-name", "carol")
    page.click("#new-token button[type=submit]")
    made = page.inner_text("#made-token")
    assert made.startswith("rlhf_")
    with httpx.Client(base_url=world.service.url, headers={"Authorization": f"Bearer {made}"}) as http:
        assert http.get("/api/v1/me").json()["name"] == "carol"
        page.once("dialog", lambda dialog: dialog.accept())  # "revoke carol? ... cannot be undone"
        page.click("button[aria-label='revoke carol']")
        page.wait_for_function("() => !document.querySelector(\"button[aria-label='revoke carol']\")")
        assert http.get("/api/v1/me").status_code == 401


def test_the_dashboard_shows_a_trainers_strings_as_text(world, page):
    """Run configs and selection records are the trainer's JSON: none of it may run in the page."""
    attack = "<img src=x onerror=window.hacked=1>"
    with world.http(world.trainer) as http:
        run = http.post(
            "/api/v1/runs",
            json={
                "env": "walker_walk",
                "method": "duo",
                "name": "odd-run",
                "config": {"budget": attack, "queries_per_session": attack},
            },
        ).json()
        segments = [{"start_step": 0, "length": LENGTH}, {"start_step": 500, "length": LENGTH}]
        batch = http.post(
            f"/api/v1/runs/{run['id']}/batches",
            json={
                "queries": [
                    {"segments": segments, "selection": {"member_probabilities": attack, "scheme": attack}},
                    {"segments": segments, "selection": {"member_probabilities": [attack, 0.5]}},
                ]
            },
        ).json()
        for name in ("constructor", "__proto__", "toString"):  # metric names are the trainer's too
            assert (
                http.post(f"/api/v1/runs/{run['id']}/metrics", json={"step": 0, "values": {name: 1.0}}).status_code
                == 201
            )
    log_in(page, f"{world.service.url}/admin", world.admin)
    page.wait_for_selector("text=odd-run")
    page.goto(f"{world.service.url}/admin#run/{run['id']}")
    page.wait_for_selector("#run-title:has-text('odd-run')")
    page.wait_for_timeout(5500)  # a refresh too (the page fixture fails on any error in the page)
    page.goto(f"{world.service.url}/admin#batch/{batch['id']}")
    page.wait_for_selector(".query")
    assert page.locator(".query").count() == 2 and attack in page.inner_text(".queries")  # shown as text
    page.wait_for_timeout(300)
    assert page.evaluate("window.hacked") is None and page.locator("#view img").count() == 0


def test_with_nothing_waiting_the_page_says_so_and_picks_up_new_pairs(world, page, clips):
    bob = token(world.service.database_url, "labeler", "bob")
    with world.http(bob) as http:  # someone else labels everything first
        while (query := http.get("/api/v1/queries/next")).status_code == 200:
            http.post(f"/api/v1/queries/{query.json()['id']}/labels", json={"choice": "equal"})
    log_in(page, f"{world.service.url}/", world.labeler)
    page.wait_for_selector("#empty:has-text('No pairs are waiting')")
    page.wait_for_selector("#status:has-text('0 waiting in the queue')")
    with world.http(world.trainer) as http:  # the trainer sends a new batch: it appears by itself
        segments = [{"start_step": 90_000, "length": LENGTH}, {"start_step": 90_500, "length": LENGTH}]
        batch = http.post(f"/api/v1/runs/{world.run['id']}/batches", json={"queries": [{"segments": segments}]}).json()
        for side, data in (("left", clips[0]), ("right", clips[1])):
            http.put(
                f"/api/v1/queries/{batch['queries'][0]['id']}/videos/{side}",
                content=data,
                headers={"Content-Type": "video/mp4"},
            )
    page.wait_for_function(
        f"() => document.getElementById('pair').dataset.queryId === '{batch['queries'][0]['id']}'", timeout=10000
    )
    page.wait_for_function(BOTH_PLAY, timeout=15000)
    assert page.locator("#empty").is_hidden()


def test_dashboard_export_link_downloads_the_run(world, page):
    log_in(page, f"{world.service.url}/admin#run/{world.run['id']}", world.admin)
    page.wait_for_selector("a[download]")
    href = page.get_attribute("a[download]", "href")
    response = page.request.get(f"{world.service.url}{href}")  # the page's session cookie
    lines = [line for line in response.text().splitlines() if line]
    assert response.status == 200 and len(lines) == 1 + QUERIES
    assert '"type": "run"' in lines[0] and '"selection"' in lines[1]


def test_a_labeler_can_pick_a_run_or_take_whatever_is_next(world, page, clips):
    with world.http(world.trainer) as http:
        other = http.post("/api/v1/runs", json={"env": "cheetah_run", "method": "entropy", "name": "second-run"}).json()
        segments = [{"start_step": 0, "length": LENGTH}, {"start_step": 500, "length": LENGTH}]
        batch = http.post(f"/api/v1/runs/{other['id']}/batches", json={"queries": [{"segments": segments}]}).json()
        other_query = batch["queries"][0]["id"]
        for side, data in (("left", clips[2]), ("right", clips[3])):
            http.put(
                f"/api/v1/queries/{other_query}/videos/{side}", content=data, headers={"Content-Type": "video/mp4"}
            )
    log_in(page, f"{world.service.url}/", world.labeler)
    page.wait_for_selector("body[data-ready=true]")
    first, _ = shown(page)
    assert first in world.first_start  # any run: the oldest pair, from the first run
    page.wait_for_function("() => document.getElementById('run').options.length === 3")
    assert "second-run · cheetah_run (1 waiting)" in page.inner_text("#run")
    page.select_option("#run", str(other["id"]))
    page.wait_for_function(f"() => document.getElementById('pair').dataset.queryId === '{other_query}'")
    page.keyboard.press("ArrowLeft")
    page.wait_for_selector("#empty:has-text('No pairs are waiting')", timeout=10000)  # that run has no more
    page.select_option("#run", "")
    page.wait_for_function(f"() => document.getElementById('pair').dataset.queryId === '{first}'")


def test_dashboard_says_why_a_pruned_video_is_missing(world, page):
    with world.http(world.labeler) as http:  # every query final, so prune may take all videos
        while (query := http.get("/api/v1/queries/next")).status_code == 200:
            http.post(f"/api/v1/queries/{query.json()['id']}/labels", json={"choice": "left"})
    env = {
        **os.environ,
        "RLHF_DATABASE_URL": world.service.database_url,
        "RLHF_MEDIA_DIR": str(world.service.media_dir),
    }
    pruned = subprocess.run(
        [sys.executable, "-m", "server", "media", "prune", "--older-than-days", "0"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
        env=env,
    )
    assert pruned.returncode == 0 and f"deleted {2 * QUERIES} video file(s)" in pruned.stdout, pruned.stderr
    log_in(page, f"{world.service.url}/admin#batch/{world.batch['id']}", world.admin)
    page.wait_for_function(f"() => document.querySelectorAll('.video-unavailable').length === {2 * QUERIES}")
    assert page.locator(".query video").count() == 0
    note = page.locator(".video-unavailable").first
    assert note.inner_text().startswith("410: the video was pruned")
    assert note.get_attribute("aria-label") == f"query {world.batch['queries'][0]['id']}, first segment"


def labels_stored(world) -> int:
    with world.http(world.admin) as http:
        return sum(len(q["labels"]) for q in http.get(f"/api/v1/batches/{world.batch['id']}").json()["queries"])


def test_a_held_key_or_a_double_click_answers_only_the_pair_on_screen(world, page):
    log_in(page, f"{world.service.url}/?undo_ms=200", world.labeler)
    page.wait_for_selector("body[data-ready=true]")
    first, _ = shown(page)
    for _ in range(6):  # a held key: one keydown, then repeats while the next pairs arrive
        page.keyboard.down("ArrowLeft")
        page.wait_for_timeout(80)
    page.keyboard.up("ArrowLeft")
    page.wait_for_function(f"() => document.getElementById('pair').dataset.queryId !== '{first}'")
    second, _ = shown(page)
    page.wait_for_selector("#answer-right:not([disabled])")
    page.dblclick("#answer-right")
    page.wait_for_function(f"() => document.getElementById('pair').dataset.queryId !== '{second}'")
    page.wait_for_timeout(1500)
    assert world.label_of(first)["choice"] == "left" and world.label_of(second)["choice"] == "right"
    assert labels_stored(world) == 2


def test_logging_out_first_sends_the_answer_in_its_undo_window(world, page):
    log_in(page, f"{world.service.url}/?undo_ms=10000", world.labeler)
    page.wait_for_selector("body[data-ready=true]")
    query_id, left_start = shown(page)
    page.keyboard.press("ArrowRight")
    page.wait_for_function(f"() => document.getElementById('pair').dataset.queryId !== '{query_id}'")
    page.click("#logout")
    page.wait_for_selector("#login:not([hidden])")
    label = world.label_of(query_id, timeout_s=0)  # stored before the session ended
    assert label is not None and label["outcome"] == expected_outcome(world, query_id, left_start, "right")


def test_an_answer_the_service_refuses_for_good_is_dropped_and_the_next_goes(world, page):
    key = outbox_of(world, world.labeler)
    log_in(page, f"{world.service.url}/?undo_ms=100", world.labeler)
    page.wait_for_selector("body[data-ready=true]")
    refused, _ = shown(page)
    page.route(
        f"**/api/v1/queries/{refused}/labels",
        lambda route: route.fulfill(status=403, content_type="application/json", body='{"detail": "a proxy says no"}'),
    )
    page.keyboard.press("ArrowLeft")
    page.wait_for_selector("#notice:has-text('was not stored: a proxy says no')", timeout=10000)
    page.wait_for_function(f"() => JSON.parse(localStorage.getItem('{key}') || '[]').length === 0")
    accepted, _ = shown(page)
    page.wait_for_selector("#answer-left:not([disabled])")
    page.keyboard.press("ArrowLeft")
    assert world.label_of(accepted) is not None and world.label_of(refused, timeout_s=0) is None
    assert page.locator("#notice").is_visible()  # the next answer going through does not hide it
    page.click("#notice-close")
    assert page.locator("#notice").is_hidden()


def test_a_slow_service_gets_one_next_request_at_a_time(world, page):
    with world.http(world.trainer) as http:  # a run with nothing waiting: the page polls
        empty = http.post("/api/v1/runs", json={"env": "walker_walk", "method": "duo", "name": "empty"}).json()
    page.add_init_script("""(() => {
      const fetch0 = window.fetch;
      window.nextStats = { inFlight: 0, most: 0, calls: 0 };
      window.fetch = (url, options) => {
        if (!String(url).includes('/queries/next')) return fetch0(url, options);
        const s = window.nextStats; s.calls += 1; s.inFlight += 1; s.most = Math.max(s.most, s.inFlight);
        return new Promise((r) => setTimeout(r, 3000)).then(() => fetch0(url, options))
          .finally(() => { s.inFlight -= 1; });
      };
    })()""")
    log_in(page, f"{world.service.url}/?run={empty['id']}", world.labeler)
    page.wait_for_selector("#empty:has-text('No pairs are waiting')", timeout=15000)
    page.wait_for_timeout(7000)
    stats = page.evaluate("window.nextStats")
    assert stats["calls"] >= 2 and stats["most"] == 1, stats


def test_when_the_session_ends_both_pages_ask_to_log_in_again_and_keep_the_answer(world, page):
    key = outbox_of(world, world.labeler)
    log_in(page, f"{world.service.url}/?undo_ms=100", world.labeler)
    page.wait_for_selector("body[data-ready=true]")
    query_id, _ = shown(page)
    page.context.clear_cookies()  # as when the session expires or is ended elsewhere
    page.keyboard.press("ArrowLeft")
    page.wait_for_selector("#login:not([hidden])", timeout=10000)
    assert json_outbox(page, key) == [query_id]  # kept for the same person
    log_in(page, f"{world.service.url}/", world.labeler)
    assert world.label_of(query_id, timeout_s=15)["choice"] == "left"
    page.goto(f"{world.service.url}/admin")
    page.fill("#token", world.admin)
    page.click("#login-form button[type=submit]")
    page.wait_for_selector("text=browser-run")
    page.context.clear_cookies()
    page.wait_for_selector("#login:not([hidden])", timeout=15000)  # at the next refresh


def json_outbox(page, key: str) -> list[int]:
    return page.evaluate(f"JSON.parse(localStorage.getItem('{key}') || '[]').map(a => a.query_id)")


def test_the_last_pair_can_still_be_undone_when_nothing_else_is_waiting(world, page):
    bob = token(world.service.database_url, "labeler", "bob")
    with world.http(bob) as http:  # everything but one pair is labelled by someone else
        for _ in range(QUERIES - 1):
            query = http.get("/api/v1/queries/next").json()
            http.post(f"/api/v1/queries/{query['id']}/labels", json={"choice": "equal"})
    log_in(page, f"{world.service.url}/?undo_ms=4000", world.labeler)
    page.wait_for_selector("body[data-ready=true]")
    last, _ = shown(page)
    page.keyboard.press("ArrowLeft")
    page.wait_for_selector("#empty:not([hidden])")
    assert page.locator("#undo").is_visible() and page.locator("#undo").is_enabled()
    page.click("#undo")
    page.wait_for_selector("#empty", state="hidden")
    page.wait_for_selector("#answer-right:not([disabled])")
    page.click("#answer-right")
    assert world.label_of(last, timeout_s=15)["choice"] == "right"
    page.wait_for_selector("#work", state="hidden", timeout=10000)  # sent: nothing left on screen


def test_a_log_in_as_someone_else_in_another_tab_restarts_this_one(world, page):
    bob = token(world.service.database_url, "labeler", "bob")
    log_in(page, f"{world.service.url}/", world.labeler)
    page.wait_for_selector("#who:has-text('alice')")
    other = page.context.new_page()  # the same browser: the same cookie jar, so alice too
    other.goto(f"{world.service.url}/")
    other.wait_for_selector("#who:has-text('alice')")
    other.click("#logout")
    page.wait_for_selector("#login:not([hidden])", timeout=10000)  # this tab is logged out as well
    other.wait_for_selector("#login:not([hidden])")
    log_in(other, f"{world.service.url}/", bob)
    other.wait_for_selector("#who:has-text('bob')")
    page.wait_for_selector("#who:has-text('bob')", timeout=10000)  # and now is bob's, not alice's answering as bob
    other.close()


def test_a_logged_in_page_that_finds_the_service_down_goes_on_when_it_is_back(world, page):
    log_in(page, f"{world.service.url}/", world.labeler)
    page.wait_for_selector("body[data-ready=true]")
    page.route(
        "**/api/v1/me",
        lambda route: route.fulfill(
            status=503, content_type="application/json", body='{"detail": "the database is unavailable"}'
        ),
    )
    page.goto(f"{world.service.url}/")  # a reload while the database is down
    page.wait_for_selector("#login-error:has-text('retrying')")
    page.unroute("**/api/v1/me")
    page.wait_for_selector("#who:has-text('alice')", timeout=10000)  # the cookie was good all along
    page.wait_for_selector("body[data-ready=true]")
    assert page.locator("#login").is_hidden()


def two_query_batch(http, name: str) -> tuple[dict, dict, int, int]:
    """A new run with one batch of two queries (no videos yet): run, batch and the query ids."""
    run = http.post("/api/v1/runs", json={"env": "walker_walk", "method": "duo", "name": name}).json()
    segments = [{"start_step": 0, "length": LENGTH}, {"start_step": 500, "length": LENGTH}]
    batch = http.post(
        f"/api/v1/runs/{run['id']}/batches", json={"queries": [{"segments": segments}, {"segments": segments}]}
    ).json()
    first, second = (q["id"] for q in batch["queries"])
    return run, batch, first, second


def test_the_batch_view_shows_new_videos_and_states_without_a_reload(world, page, clips):
    with world.http(world.trainer) as http:
        run, batch, first, second = two_query_batch(http, "fresh-run")
        log_in(page, f"{world.service.url}/admin#batch/{batch['id']}", world.admin)
        page.wait_for_function("() => document.querySelectorAll('.query .no-video').length === 4")
        assert page.inner_text(f".query[data-query='{first}'] .query-status") == "pending"
        page.evaluate("document.querySelector('#view h2').dataset.kept = '1'")  # the frame is not rebuilt
        for side, data in (("left", clips[0]), ("right", clips[1])):
            http.put(f"/api/v1/queries/{first}/videos/{side}", content=data, headers={"Content-Type": "video/mp4"})
    page.wait_for_function(
        f"() => document.querySelectorAll(\".query[data-query='{first}'] video\").length === 2", timeout=12000
    )
    assert page.inner_text(f".query[data-query='{first}'] .query-status") == "ready"
    page.wait_for_function(
        f"() => [...document.querySelectorAll(\".query[data-query='{first}'] video\")].every(v => v.readyState >= 2)"
    )
    page.evaluate(f"document.querySelector(\".query[data-query='{first}'] video\").dataset.kept = '1'")
    with world.http(world.labeler) as http:
        assert http.get("/api/v1/queries/next", params={"run_id": run["id"]}).json()["id"] == first
        assert http.post(f"/api/v1/queries/{first}/labels", json={"choice": "left"}).status_code == 201
    page.wait_for_selector(f".query[data-query='{first}'] .query-status:has-text('labeled')", timeout=12000)
    assert "alice: " in page.inner_text(f".query[data-query='{first}'] dl")
    assert page.locator(f".query[data-query='{second}'] .no-video").count() == 2  # nothing uploaded there yet
    assert page.evaluate(f"document.querySelector(\".query[data-query='{first}'] video\").dataset.kept") == "1"
    assert page.evaluate("document.querySelector('#view h2').dataset.kept") == "1"


def test_a_keyboard_user_keeps_the_focus_on_the_answer_buttons(world, page):
    log_in(page, f"{world.service.url}/?undo_ms=3000", world.labeler)
    page.wait_for_selector("body[data-ready=true]")
    first, _ = shown(page)
    page.focus("#answer-left")
    page.keyboard.press("Enter")
    page.wait_for_function(f"() => document.getElementById('pair').dataset.queryId !== '{first}'")
    page.wait_for_function("() => document.activeElement?.id === 'answer-left'")  # not back on the page
    page.focus("#undo")
    page.keyboard.press("Enter")  # taken back: the same pair, focus on the answer that was undone
    page.wait_for_function(f"() => document.getElementById('pair').dataset.queryId === '{first}'")
    page.wait_for_function("() => document.activeElement?.id === 'answer-left'")
    page.focus("#answer-right")
    page.keyboard.down("Enter")  # Enter held on the focused button: one answer, not one per pair that comes
    page.wait_for_function(f"() => document.getElementById('pair').dataset.queryId !== '{first}'")
    page.wait_for_function("() => document.activeElement?.id === 'answer-right'")
    second, _ = shown(page)
    for _ in range(3):  # the key's repeats, with the next pair on screen and its button focused
        page.keyboard.down("Enter")
        page.wait_for_timeout(50)
    page.keyboard.up("Enter")
    page.wait_for_timeout(300)
    assert shown(page)[0] == second
    assert world.label_of(first, timeout_s=10)["choice"] == "right"
    page.wait_for_timeout(500)
    assert labels_stored(world) == 1
    page.focus("#answer-left")
    page.keyboard.press("Enter")  # the second pair's answer, in its undo window
    page.wait_for_function(f"() => document.getElementById('pair').dataset.queryId !== '{second}'")
    page.focus("#undo")  # on Undo when its answer is sent: back on the answer buttons, not the page
    assert page.evaluate("document.activeElement?.id") == "undo"
    page.wait_for_function("() => document.getElementById('undo').disabled", timeout=10000)
    assert page.evaluate("document.activeElement?.id") == "answer-left"


def test_an_admin_closes_a_batch_that_waits_on_pairs_nobody_will_answer(world, page, clips):
    with world.http(world.trainer) as http:
        run, batch, first, second = two_query_batch(http, "stuck-run")
        for query in (first, second):
            for side, data in (("left", clips[0]), ("right", clips[1])):
                http.put(f"/api/v1/queries/{query}/videos/{side}", content=data, headers={"Content-Type": "video/mp4"})
    with world.http(world.labeler) as http:
        assert http.get("/api/v1/queries/next", params={"run_id": run["id"]}).json()["id"] == first
        assert http.post(f"/api/v1/queries/{first}/labels", json={"choice": "left"}).status_code == 201
    log_in(page, f"{world.service.url}/admin#batch/{batch['id']}", world.admin)
    page.wait_for_selector("#close-batch:visible")
    page.once("dialog", lambda dialog: dialog.dismiss())  # thought better of it: nothing changes
    page.click("#close-batch")
    page.wait_for_timeout(500)
    with world.http(world.admin) as http:
        assert http.get(f"/api/v1/batches/{batch['id']}").json()["status"] == "open"
    page.once("dialog", lambda dialog: dialog.accept())
    page.click("#close-batch")
    page.wait_for_selector("#batch-summary:has-text('closed')")
    assert page.inner_text(f".query[data-query='{second}'] .query-status") == "expired"
    assert page.inner_text(f".query[data-query='{first}'] .query-status") == "labeled"
    assert page.locator("#close-batch").is_hidden()
    with world.http(world.admin) as http:
        stored = http.get(f"/api/v1/batches/{batch['id']}").json()
        assert stored["status"] == "closed" and stored["n_labeled"] == 1
    with world.http(world.labeler) as http:  # the expired pair is offered to nobody
        assert http.get("/api/v1/queries/next", params={"run_id": run["id"]}).status_code == 204


def test_the_dashboard_shows_how_fast_a_run_asks_and_is_answered_and_how_old_the_answers_are(world, page, clips):
    with world.http(world.trainer) as trainer, world.http(world.labeler) as labeler:
        run = trainer.post(
            "/api/v1/runs",
            json={
                "env": "walker_walk",
                "method": "duo",
                "name": "paced-run",
                "config": {"budget": 40, "wait": False, "max_unanswered": 4},
            },
        ).json()
        pairs = [
            {"segments": [{"start_step": 1000 * i, "length": LENGTH}, {"start_step": 1000 * i + 500, "length": LENGTH}]}
            for i in range(4)
        ]
        batch = trainer.post(
            f"/api/v1/runs/{run['id']}/batches", json={"queries": pairs, "step": 1000, "updates": 900}
        ).json()
        for q, (first, second) in zip(batch["queries"], zip(clips[::2], clips[1::2])):
            for side, data in (("left", first), ("right", second)):
                trainer.put(
                    f"/api/v1/queries/{q['id']}/videos/{side}", content=data, headers={"Content-Type": "video/mp4"}
                )
        for step in (1300, 1600):  # two answers, 300 and 600 env steps after the pairs were selected
            assert (
                trainer.put(
                    f"/api/v1/runs/{run['id']}/progress", json={"step": step, "updates": step - 100}
                ).status_code
                == 200
            )
            query = labeler.get("/api/v1/queries/next", params={"run_id": run["id"]}).json()
            assert labeler.post(f"/api/v1/queries/{query['id']}/labels", json={"choice": "left"}).status_code == 201
        # a newer session withdraws the two pairs nobody was handed: the budget gets them back
        later = trainer.post(
            f"/api/v1/runs/{run['id']}/batches",
            json={"queries": pairs[:2], "step": 2000, "updates": 1900, "withdraw_superseded": True},
        ).json()
        assert len(later["withdrew"]) == 2
    log_in(page, f"{world.service.url}/admin", world.admin)
    page.wait_for_selector("text=paced-run")
    row = page.locator("tr", has_text="paced-run").inner_text()
    assert "4 / 40" in row  # asked: six posted, two withdrawn
    page.goto(f"{world.service.url}/admin#run/{run['id']}")
    page.wait_for_selector("#pace-summary:has-text('asked')")
    assert page.inner_text("#pace-summary") == (
        "4 asked, 2 answered, 2 unanswered now (at most 4 unanswered at once); 2 withdrawn unseen (budget given back)"
    )
    rates = page.locator("table[aria-label='Pace'] tbody tr")
    # the run is seconds old: its recent rate is over its life so far, not 4 over ten minutes (0.4)
    assert "since the run began" in page.inner_text("table[aria-label='Pace'] thead")
    name, recent = rates.nth(0).inner_text().split("\t")[:2]
    assert name == "queries asked" and float(recent.removesuffix(" / min")) > 0.4
    name, recent = rates.nth(1).inner_text().split("\t")[:2]
    assert name == "answers" and float(recent.removesuffix(" / min")) > 0.2
    ages = page.locator("#pace-ages tr")
    assert ages.nth(0).inner_text().split("\t") == ["environment steps", "450", "450", "570"]  # median, mean, p90
    assert ages.nth(1).inner_text().split("\t") == ["policy updates", "450", "450", "570"]
    assert ages.nth(2).inner_text().startswith("seconds")
    assert page.evaluate("Chart.getChart('chart-age').data.datasets[0].data") == [
        {"x": 1300, "y": 300},
        {"x": 1600, "y": 600},
    ]
    timeline = page.evaluate("Chart.getChart('chart-pace').data.datasets.map(d => [d.label, d.data.map(p => p.y)])")
    assert timeline == [["queries asked", [4, 4, 4, 4]], ["labels given", [0, 1, 2, 2]]]
    assert "(2 withdrawn)" in page.inner_text("#batch-rows")
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "dashboard-pace.png"), full_page=True)


def test_the_dashboard_plays_the_policy_videos_and_two_side_by_side(world, page, clips):
    """Policy videos uploaded at three evaluations: a timeline latest first, the latest playing
    on the left (its time advances), an earlier one compared on the right; a new evaluation
    appears on the next refresh without stopping the one being compared."""
    with world.http(world.trainer) as http:
        for step, queries in ((0, 0), (5000, 8)):
            response = http.put(
                f"/api/v1/runs/{world.run['id']}/evaluations/{step}/video",
                content=clips[step // 5000],
                params={"queries": queries, "labels": queries},
                headers={"Content-Type": "video/mp4"},
            )
            assert response.status_code == 200, response.text
    log_in(page, f"{world.service.url}/admin#run/{world.run['id']}", world.admin)
    page.wait_for_selector("#policy-timeline li[data-step]")
    assert page.locator("#policy-timeline li").all_inner_texts()[0].startswith("step 5,000")
    playing = """(id) => { const v = document.getElementById(id);
      return v.readyState >= 2 && v.videoWidth === %d && !v.paused && v.currentTime > 0.1; }""".replace("%d", str(SIZE))
    page.wait_for_function(playing, arg="policy-left", timeout=15_000)
    assert page.get_attribute("#policy-left", "data-step") == "5000"
    t0 = page.evaluate("document.getElementById('policy-left').currentTime")
    page.wait_for_timeout(400)
    assert page.evaluate("document.getElementById('policy-left').currentTime") != t0  # it plays
    page.click("button[aria-label='compare step 0']")
    page.wait_for_function(playing, arg="policy-right", timeout=15_000)
    assert page.get_attribute("#policy-right", "data-step") == "0"
    assert "step 0 · 0 queries asked" in page.inner_text("#policy-right-caption")
    with world.http(world.trainer) as http:  # a third evaluation arrives while the page is open
        http.put(
            f"/api/v1/runs/{world.run['id']}/evaluations/10000/video",
            content=clips[2],
            params={"queries": 16, "labels": 16},
            headers={"Content-Type": "video/mp4"},
        )
    page.wait_for_function("() => document.querySelectorAll('#policy-timeline li').length === 3", timeout=20_000)
    page.wait_for_function(
        "() => document.getElementById('policy-left').dataset.step === '10000'"
    )  # follows the latest
    assert page.get_attribute("#policy-right", "data-step") == "0"  # the comparison stays
    page.wait_for_function(playing, arg="policy-left", timeout=15_000)
    page.screenshot(path=str(ARTIFACTS / "dashboard-policy-videos.png"), full_page=True)


def test_the_labelling_page_shows_the_latest_policy_video_on_request(world, page, clips):
    with world.http(world.trainer) as http:
        for step in (0, 5000):
            http.put(
                f"/api/v1/runs/{world.run['id']}/evaluations/{step}/video",
                content=clips[step // 5000],
                params={"queries": step // 1000, "labels": step // 1000},
                headers={"Content-Type": "video/mp4"},
            )
    asked: list[str] = []
    page.on("request", lambda r: asked.append(r.url) if "/evaluations" in r.url else None)
    log_in(page, world.service.url, world.labeler)
    shown(page)
    page.wait_for_function(BOTH_PLAY)
    assert asked == []  # nothing is fetched for it until the person asks
    page.click("#policy summary")
    page.wait_for_function(
        """() => { const v = document.getElementById('policy-video');
      return !v.hidden && v.readyState >= 2 && !v.paused && v.currentTime > 0.1; }""",
        timeout=15_000,
    )
    assert page.get_attribute("#policy-video", "data-step") == "5000"
    assert "at step 5,000, after 5 queries" in page.inner_text("#policy-caption")
    assert len(asked) == 1
    page.click("#policy summary")  # closed: it stops
    page.wait_for_function("() => document.getElementById('policy-video').paused")
    page.keyboard.press("ArrowLeft")  # the keys still answer the pair
    page.wait_for_function("() => document.getElementById('undo').disabled === false")


def test_the_dashboard_of_a_run_with_no_task_reward_shows_no_true_return(world, page):
    with world.http(world.trainer) as http:
        run = http.post(
            "/api/v1/runs", json={"env": "quadruped_walk", "method": "duo", "name": "wave", "task_reward": False}
        ).json()
        for step, value in ((0, -40.0), (5000, 12.5)):
            http.post(
                f"/api/v1/runs/{run['id']}/metrics",
                json={"step": step, "values": {"learned_return": value, "reward_accuracy": 0.9}},
            )
    log_in(page, f"{world.service.url}/admin#run/{run['id']}", world.admin)
    page.wait_for_function("() => Chart.getChart('chart-return')?.data.datasets[0].data.length === 2")
    assert (
        page.evaluate("Chart.getChart('chart-return').options.plugins.title.text")
        == "learned reward's return (its own scale)"
    )
    assert page.evaluate("Chart.getChart('chart-return').data.datasets[0].data.map(p => p.y)") == [-40.0, 12.5]
    assert "taught with no task reward: judge it by the policy's videos" in page.inner_text("#run-summary")
    assert "true return" not in page.inner_text("#view")
