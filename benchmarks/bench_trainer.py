"""`make bench-trainer`: what one training step costs on this machine, part by part.

Times SAC updates at the network/batch sizes of the presets (1 and 2 torch threads, float32
and bfloat16 autocast) and the other parts of an environment step, as medians of repeated runs.
Run it on an otherwise idle machine; the cpu preset in trainer/config.py is sized from it.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from trainer.buffer import ReplayBuffer
from trainer.envs import make_env
from trainer.reward_model import RewardConfig, RewardEnsemble
from trainer.sac import SAC, Batch, SACConfig


def median_ms(fn, repeats: int, warmup: int = 10) -> float:
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - started) * 1000)
    return statistics.median(samples)


def update_ms(hidden: int, batch_size: int, threads: int, fast: bool, repeats: int) -> float:
    """One SAC update; `fast`: the cpu preset's path (bf16 autocast of the networks, fused Adam),
    else float32 with torch's per-tensor Adam."""
    torch.set_num_threads(threads)
    config = SACConfig(hidden_dim=hidden, hidden_depth=2, batch_size=batch_size, bf16=fast, fused_adam=fast)
    agent = SAC(24, 6, config, torch.device("cpu"))
    batch = Batch(
        torch.randn(batch_size, 24),
        torch.rand(batch_size, 6) * 2 - 1,
        torch.randn(batch_size, 1),
        torch.randn(batch_size, 24),
        torch.ones(batch_size, 1),
    )
    return median_ms(lambda: agent.update(batch), repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument(
        "--parts",
        default="steps,sb3",
        help="steps: the step-cost table; sb3: beside Stable-Baselines3 (benchmarks/bench_sb3.py)",
    )
    parser.add_argument("--sb3-trials", type=int, default=3, help="alternating trials of the SB3 comparison")
    parser.add_argument("--sb3-steps", type=int, default=3000, help="learning steps per loop trial")
    args = parser.parse_args()
    parts = set(args.parts.split(","))
    if "steps" in parts:
        step_costs(args)
    if "sb3" in parts:
        import json
        from pathlib import Path

        import bench_sb3

        result = bench_sb3.compare(repeats=args.sb3_trials, learning_steps=args.sb3_steps)
        text = bench_sb3.report(result)
        print("\n" + text)
        out = Path(__file__).parent / "results"
        (out / "trainer-sb3.txt").write_text(text + "\n")
        (out / "trainer-sb3.json").write_text(json.dumps(result, indent=2) + "\n")


def step_costs(args) -> None:
    torch.set_flush_denormal(True)
    print("SAC update (walker_walk sizes: obs 24, action 6), median ms")
    print(f"{'networks, batch':<22}{'threads':>8}{'float32':>10}{'bf16+fused':>12}")
    for hidden, batch_size, repeats in ((256, 256, args.repeats), (512, 256, args.repeats // 2), (1024, 1024, 10)):
        for threads in (1, 2):
            fp32 = update_ms(hidden, batch_size, threads, False, repeats)
            bf16 = update_ms(hidden, batch_size, threads, True, repeats)
            print(f"{f'2x{hidden}, {batch_size}':<22}{threads:>8}{fp32:>10.2f}{bf16:>12.2f}")
    torch.set_num_threads(1)
    agent = SAC(24, 6, SACConfig(hidden_dim=256, batch_size=256), torch.device("cpu"))
    obs = np.random.default_rng(0).normal(size=24).astype(np.float32)
    buffer = ReplayBuffer(60_000, 24, 6, 18)
    buffer.total = 60_000
    rng = np.random.default_rng(0)
    ensemble = RewardEnsemble(30, RewardConfig(), torch.device("cpu"))
    row = np.random.default_rng(1).normal(size=(1, 30)).astype(np.float32)
    env = make_env("walker_walk", 0)
    env.reset()
    zero = np.zeros(6)
    print("\nother parts of a step (1 thread), median ms")
    print(f"  act (actor forward)        {median_ms(lambda: agent.act(obs), 500):.3f}")
    print(f"  buffer sample, batch 256   {median_ms(lambda: buffer.sample(256, rng, torch.device('cpu')), 500):.3f}")
    print(f"  reward prediction, 1 row   {median_ms(lambda: ensemble.predict(row), 500):.3f}")
    print(f"  env step + state copy      {median_ms(lambda: (env.sim_state(), env.step(zero)), 500):.3f}")
    inputs = np.random.default_rng(2).normal(size=(100_000, 30)).astype(np.float32)
    print(f"  relabel 100,000 rows       {median_ms(lambda: ensemble.predict(inputs), 5, warmup=1):.1f}")


if __name__ == "__main__":
    main()
