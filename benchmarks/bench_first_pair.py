"""`make bench-first-pair`: how long a new user waits from `make run` to the first pair.

Starts `rlhf demo` (what `make run` runs after the set-up: the service, a DUO trainer on
walker_walk with the `cpu` preset, its render worker) on a fresh data folder and a port of its
own, reads the labeler token it prints, and asks `GET /api/v1/queries/next` as the labelling
page does until a pair is ready with its videos; the time from the start to that answer is the
figure. The trainer's random and pre-training steps (1000 + 4000) and the rendering of the
first session's 20 pairs are most of it. Then it stops the demo as Ctrl-C does.

`--env` (repeatable; default walker_walk and Gymnasium's Hopper-v5) names the tasks timed, each
on its own. `--checkout DIR` (repeatable) times the demo of another checkout of the project with this
virtual environment (e.g. a `git worktree` of an older commit), alternating with the others in
each trial, so that old and new are compared side by side in one sitting. Run it on an idle
machine: the trainer and the render worker use both cores.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent


def first_pair_s(checkout: Path, port: int, timeout_s: float, env_name: str = "walker_walk") -> float:
    with tempfile.TemporaryDirectory() as data:
        env = {**os.environ, "PYTHONPATH": str(checkout), "PYTHONUNBUFFERED": "1"}
        started = time.monotonic()
        proc = subprocess.Popen(
            [sys.executable, "-m", "server", "demo", "--data-dir", data, "--port", str(port), "--env", env_name],
            cwd=checkout,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        try:
            token = None
            for line in proc.stdout:
                match = re.match(r"labeler token\s+(\S+)", line)
                if match:
                    token = match.group(1)
                    break
            if token is None:
                raise RuntimeError(f"the demo of {checkout} printed no labeler token (exit {proc.poll()})")
            with httpx.Client(
                base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {token}"}
            ) as client:
                while time.monotonic() - started < timeout_s:
                    response = client.get("/api/v1/queries/next")
                    if response.status_code == 200 and response.json().get("videos"):
                        return time.monotonic() - started
                    if proc.poll() is not None:
                        raise RuntimeError(f"the demo of {checkout} exited ({proc.returncode})")
                    time.sleep(0.25)
            raise RuntimeError(f"no pair within {timeout_s:.0f} s")
        finally:
            os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C in a terminal: the whole process group
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--checkout",
        type=Path,
        action="append",
        default=[],
        help="another checkout to time beside this one (repeatable)",
    )
    parser.add_argument(
        "--env", action="append", default=[], help="a task to time (repeatable; default: walker_walk and Hopper-v5)"
    )
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--port", type=int, default=8765)
    parser.add_argument("--timeout", type=float, default=600.0)
    args = parser.parse_args()
    checkouts = [c.resolve() for c in args.checkout] + [ROOT]
    envs = args.env or ["walker_walk", "Hopper-v5"]
    times: dict[tuple[str, Path], list[float]] = {(e, c): [] for e in envs for c in checkouts}
    for trial in range(args.trials):
        for env_name in envs:
            for checkout in checkouts:  # alternating, so that drift hits every checkout alike
                seconds = first_pair_s(checkout, args.port, args.timeout, env_name)
                times[(env_name, checkout)].append(seconds)
                print(f"trial {trial + 1}: {env_name}, {checkout}: first pair after {seconds:.1f} s", flush=True)
    print(f"\nfrom `rlhf demo` (make run) to the first pair on the labelling page, median of {args.trials} trials:")
    for (env_name, checkout), values in times.items():
        print(
            f"  {statistics.median(values):6.1f} s   {env_name:<12} {checkout}   ({', '.join(f'{v:.1f}' for v in values)})"
        )


if __name__ == "__main__":
    main()
