"""A Gymnasium task through the whole system (issue 41): `rlhf train --env Hopper-v5 --server`,
its pairs rendered from saved states into videos that play in Chromium, labelled by `rlhf teacher`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.e2e.test_system import TINY, system, wait_for  # noqa: F401  (system: the fixture)
from trainer.render import decode_frames

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
HOPPER = [("Hopper-v5" if arg == "walker_walk" else arg) for arg in TINY]  # the same tiny run, on Hopper

PLAYS = """() => { const v = document.getElementById('v');
  return v.readyState >= 2 && v.duration > 0 && v.videoWidth === 96 && !v.paused && v.currentTime > 0.2; }"""


@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed (scripts/setup.sh)")
def test_hopper_trains_through_the_service_and_its_videos_play_in_chromium(system, tmp_path):  # noqa: F811
    system.teacher()
    trainer = system.spawn(
        [
            "train",
            *HOPPER,
            "--server",
            system.service.url,
            "--token",
            system.trainer_token,
            "--out",
            str(tmp_path / "run"),
        ],
        "trainer.log",
    )
    wait_for(trainer, 420, system)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    run_id = json.loads((tmp_path / "run" / "service-run.json").read_text())["run_id"]
    run = system.get(f"/api/v1/runs/{run_id}")
    assert run["env"] == "Hopper-v5" and run["status"] == "finished"
    assert summary["queries"] > 0 and summary["labels"] == summary["queries"] == run["n_labels"]
    urls = []
    for batch in system.get(f"/api/v1/runs/{run_id}/batches"):
        for query in system.get(f"/api/v1/batches/{batch['id']}")["queries"]:
            assert query["status"] == "labeled" and query["labels"][0]["source"] == "scripted"
            # the oracle judged by the segments' own rewards: Hopper's, exact (no padding across a fall)
            first, second = (sum(s["true_rewards"]) for s in query["segments"])
            assert query["labels"][0]["outcome"] == ("second" if second > first else "first")
            for side in ("left", "right"):
                frames = decode_frames(httpx.get(f"{system.service.url}{query['videos'][side]}", timeout=30).content)
                assert frames.shape == (query["segments"][0]["length"], 96, 96, 3) and frames.std() > 10
            urls.append(f"{system.service.url}{query['videos']['left']}")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=CHROMIUM,
            args=["--no-sandbox", "--disable-gpu", "--no-first-run", "--autoplay-policy=no-user-gesture-required"],
        )
        try:
            page = browser.new_page()
            for url in urls[:2]:
                page.set_content(f'<video id="v" src="{url}" muted autoplay loop playsinline></video>')
                page.wait_for_function(PLAYS, timeout=15000)  # it loads, has its size, and its time moves
        finally:
            browser.close()
    assert np.isfinite(summary["reward_accuracy"])
