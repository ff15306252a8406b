"""`make bench-render`: the query pipeline's render step on this CPU (issue 5).

1. Milliseconds to render (MuJoCo on EGL, llvmpipe here) and encode (H.264/MP4) one pair of
   50-step segments at the default 224x224, for walker_walk, a Meta-World task and a Gymnasium
   one (Hopper-v5, through its own rgb_array renderer); medians
   over `--pairs` pairs, after the renderer's first frame (the GL context is made once). Each
   task twice, side by side: with the renderer's mesh simplification (the default) and with the
   full meshes, with their triangle counts.
2. The time from a batch being selected to its queries being ready in the service: a real
   `rlhf serve` on a temporary SQLite file, the trainer's label source posting a batch of
   `--batch` pairs and its render worker process rendering and uploading them; measured to
   the first and to the last query becoming `ready` (polled every 20 ms).

Aim: under one second a pair.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from trainer.envs import make_env, random_rollout_states  # noqa: E402
from trainer.labels import PendingQuery, SessionContext  # noqa: E402
from trainer.render import SegmentRenderer, VideoSpec, encode_mp4, video_fps  # noqa: E402


def pair_costs(name: str, pairs: int, spec: VideoSpec, simplify: bool = True) -> tuple[float, float, int]:
    states = random_rollout_states(name, 50 * (2 * pairs + 1))
    render_s, encode_s = [], []
    with SegmentRenderer(name, spec, simplify=simplify) as renderer:
        triangles = renderer.triangles[1]
        renderer.frames(states[:1])  # the GL context and first frame
        for i in range(pairs):
            started = time.perf_counter()
            frames = [renderer.frames(states[50 * (2 * i + k) : 50 * (2 * i + k + 1)]) for k in (1, 2)]
            rendered = time.perf_counter()
            for f in frames:
                encode_mp4(f, renderer.fps)
            render_s.append(rendered - started)
            encode_s.append(time.perf_counter() - rendered)
    return statistics.median(render_s), statistics.median(encode_s), triangles


def batch_to_ready(name: str, batch: int, spec: VideoSpec) -> tuple[float, float, float]:
    from server import migrate, repository
    from server.db import Database, make_engine
    from tests.conftest import ServiceProcess, free_port
    from trainer.service import RenderWorker, ServiceClient, ServiceLabelSource

    folder = Path(tempfile.mkdtemp(prefix="bench-render-"))
    url = f"sqlite:///{folder / 'rlhf.sqlite3'}"
    migrate.upgrade(url)
    database = Database(make_engine(url, pool_size=1))
    with database.session(write=True) as session:
        _, token = repository.create_annotator(session, "bench", "admin")
        session.commit()
    database.dispose()
    service = ServiceProcess(url, folder / "media", free_port(), folder / "service.log").start()
    worker = RenderWorker(name, service.url, token, spec.width, spec.height)
    try:
        client = ServiceClient(service.url, token)
        run = client.create_run(name, "duo", None, {})
        fps = video_fps(make_env(name, 0))
        source = ServiceLabelSource(
            client,
            run["id"],
            max_skips=3,
            renderer=worker,
            wait=False,
            video={"width": spec.width, "height": spec.height, "fps": fps},
        )
        # warm the worker (its imports and GL context) with one pair before timing
        states = random_rollout_states(name, 50 * (2 * batch + 2))
        queries = [_query(i, states) for i in range(batch + 1)]
        source.submit(queries[:1], SessionContext(0.0, 50))
        worker.wait(120)
        started = time.perf_counter()
        ids = source.submit(queries[1:], SessionContext(0.0, 50))
        posted = time.perf_counter() - started
        first = last = None
        admin = httpx.Client(base_url=service.url, headers={"Authorization": f"Bearer {token}"})
        batch_id = admin.get(f"/api/v1/runs/{run['id']}/batches").json()[-1]["id"]
        while last is None and time.perf_counter() - started < 600:
            detail = admin.get(f"/api/v1/batches/{batch_id}").json()
            ready = sum(q["status"] == "ready" for q in detail["queries"])
            now = time.perf_counter() - started
            if ready and first is None:
                first = now
            if ready == len(ids):
                last = now
            time.sleep(0.02)
        admin.close()
        client.close()
        return posted, first or float("nan"), last or float("nan")
    finally:
        worker.close()
        service.stop()


def _query(i: int, states: np.ndarray) -> PendingQuery:
    a, b = states[100 * i : 100 * i + 50], states[100 * i + 50 : 100 * i + 100]
    zeros = np.zeros((50, 1), np.float32)
    return PendingQuery(
        i, 100 * i, 100 * i + 50, zeros, zeros, np.zeros(50), np.zeros(50), first_sim_states=a, second_sim_states=b
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=10)
    parser.add_argument("--batch", type=int, default=20)
    parser.add_argument("--size", type=int, default=224)
    args = parser.parse_args()
    spec = VideoSpec(args.size, args.size)
    print(f"one pair of 50-step segments at {args.size}x{args.size}, medians of {args.pairs} pairs")
    worst = 0.0
    for name in ("walker_walk", "drawer-open", "Hopper-v5"):
        for simplify in (True, False):
            render_s, encode_s, triangles = pair_costs(name, args.pairs, spec, simplify)
            if simplify:
                worst = max(worst, render_s + encode_s)
            meshes = "simplified" if simplify else "full meshes"
            print(
                f"  {name:<12} {meshes:<12} {triangles:6d} mesh triangles  render {render_s * 1000:7.1f} ms  "
                f"encode {encode_s * 1000:6.1f} ms  pair {(render_s + encode_s) * 1000:7.1f} ms"
            )
    print(f"aim: under 1000 ms a pair (the default, simplified) -> {'met' if worst < 1.0 else 'not met'}")
    posted, first, last = batch_to_ready("walker_walk", args.batch, spec)
    print(f"batch of {args.batch} pairs, walker_walk, through a real service (SQLite) and the render worker:")
    print(
        f"  posted in {posted * 1000:.0f} ms; first query ready after {first:.2f} s, all {args.batch} after "
        f"{last:.2f} s ({last / args.batch * 1000:.0f} ms a pair)"
    )


if __name__ == "__main__":
    main()
