"""`make bench-webui`: how fast the labelling page is on a local service, in Debian's Chromium.

A real `rlhf serve` on a temporary SQLite file with `--queries` real walker_walk pairs (224x224
MP4). Measured inside the page (performance.now(), from the navigation's start):
- load: the page interactive (logged in by cookie, first pair fetched and shown) and both
  videos playing; medians over `--loads` fresh loads;
- next: from an answer (a key press) to the next pair shown and to both its videos playing;
  medians over `--answers` answers.
Aim: interactive in under a second, the next pair shown in under 200 ms.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from server import migrate, repository  # noqa: E402
from server.db import Database, make_engine  # noqa: E402
from tests.conftest import ServiceProcess, free_port  # noqa: E402
from trainer.envs import random_rollout_states  # noqa: E402
from trainer.render import SegmentRenderer, VideoSpec, encode_mp4  # noqa: E402

ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--autoplay-policy=no-user-gesture-required",
]


def make_tokens(url: str) -> dict[str, str]:
    database = Database(make_engine(url, pool_size=1))
    tokens = {}
    with database.session(write=True) as session:
        for role in ("trainer", "labeler"):
            tokens[role] = repository.create_annotator(session, f"bench-{role}", role)[1]
        session.commit()
    database.dispose()
    return tokens


def seed(service: ServiceProcess, token: str, queries: int, length: int = 50) -> None:
    states = random_rollout_states("walker_walk", 2 * queries * length)
    with SegmentRenderer("walker_walk", VideoSpec()) as renderer:
        clips = [
            encode_mp4(renderer.frames(np.array(states[i : i + length])), renderer.fps)
            for i in range(0, len(states), length)
        ]
    with httpx.Client(base_url=service.url, headers={"Authorization": f"Bearer {token}"}, timeout=60) as http:
        run = http.post("/api/v1/runs", json={"env": "walker_walk", "method": "duo"}).json()
        body = {
            "queries": [
                {
                    "segments": [
                        {"start_step": 2 * i * length, "length": length},
                        {"start_step": (2 * i + 1) * length, "length": length},
                    ]
                }
                for i in range(queries)
            ]
        }
        batch = http.post(f"/api/v1/runs/{run['id']}/batches", json=body).json()
        for q, first, second in zip(batch["queries"], clips[::2], clips[1::2]):
            for side, data in (("left", first), ("right", second)):
                http.put(
                    f"/api/v1/queries/{q['id']}/videos/{side}", content=data, headers={"Content-Type": "video/mp4"}
                )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--loads", type=int, default=5)
    parser.add_argument("--answers", type=int, default=20)
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    folder = Path(tempfile.mkdtemp(prefix="bench-webui-"))
    url = f"sqlite:///{folder / 'rlhf.sqlite3'}"
    migrate.upgrade(url)
    tokens = make_tokens(url)
    service = ServiceProcess(url, folder / "media", free_port(), folder / "service.log").start()
    try:
        seed(service, tokens["trainer"], args.answers + args.loads + 5)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS)
            context = browser.new_context(viewport={"width": 1280, "height": 860})
            context.request.post(f"{service.url}/api/v1/session", data={"token": tokens["labeler"]})
            page = context.new_page()
            ready, playing = [], []
            for _ in range(args.loads):
                page.goto(f"{service.url}/?undo_ms=100")
                page.wait_for_function(
                    "() => window.rlhfTimings && window.rlhfTimings.playing.length > 0", timeout=30000
                )
                t = page.evaluate("window.rlhfTimings")
                ready.append(t["ready"])
                playing.append(t["playing"][0])
            shown_after, playing_after = [], []
            for i in range(args.answers):
                page.keyboard.press("ArrowLeft")
                page.wait_for_function(f"() => window.rlhfTimings.playing.length > {i + 1}", timeout=30000)
                t = page.evaluate("window.rlhfTimings")
                shown_after.append(t["shown"][i + 1] - t["answered"][i])
                playing_after.append(t["playing"][i + 1] - t["answered"][i])
            browser.close()
    finally:
        service.stop()
    med = statistics.median
    print(
        f"labelling page on a local service, Debian Chromium headless, medians ({args.loads} loads, {args.answers} answers):"
    )
    print(f"  interactive (first pair shown)   {med(ready):7.0f} ms   both videos playing {med(playing):7.0f} ms")
    print(
        f"  answer -> next pair shown        {med(shown_after):7.0f} ms   both videos playing {med(playing_after):7.0f} ms"
    )
    print(
        f"aim: interactive under 1000 ms -> {'met' if med(ready) < 1000 else 'not met'}; "
        f"next pair under 200 ms -> {'met' if med(shown_after) < 200 else 'not met'}"
    )


if __name__ == "__main__":
    main()
