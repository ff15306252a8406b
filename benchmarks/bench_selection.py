"""`make bench-selection`: time of DUO's whole selection (and of each step) on this CPU.

A buffer of 100 walker_walk-sized episodes (obs 24, action 6, 1000 steps each), the cpu
preset's actor (2x256) and the reward ensemble (3 members, 3x256); a session batch of 100,
so the pool holds 1,000 candidate pairs of 50-step segments, xi_U keeps 200 and k-means
scans K = 1..100. Medians over `--repeats` runs, one torch thread (as training runs).

In training the buffer holds every member's reward of every row from the last relabel, so the
selection reads the pool's rewards instead of running the ensemble; the uncached time is
printed beside it.
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import numpy as np
import torch

from trainer.buffer import ReplayBuffer
from trainer.queries import diversity, schemes
from trainer.reward_model import RewardConfig, RewardEnsemble
from trainer.sac import SAC, SACConfig, fast_bf16


def timed(fn, repeats: int) -> tuple[float, object]:
    samples, result = [], None
    for _ in range(repeats):
        started = time.perf_counter()
        result = fn()
        samples.append(time.perf_counter() - started)
    return statistics.median(samples), result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--batch", type=int, default=100)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    steps = args.episodes * 1000
    buffer = ReplayBuffer(steps, 24, 6, 18, reward_members=3)
    buffer.obs[:] = rng.normal(size=buffer.obs.shape)
    buffer.actions[:] = np.tanh(rng.normal(size=buffer.actions.shape))
    buffer.total = steps
    buffer.episode_starts = list(range(0, steps, 1000))
    buffer.episode_lengths = [1000] * args.episodes
    agent = SAC(24, 6, SACConfig(hidden_dim=256, hidden_depth=2), torch.device("cpu"))
    ensemble = RewardEnsemble(30, RewardConfig(), torch.device("cpu"))
    starts, lengths = buffer.stored_episodes()
    bf16 = fast_bf16(torch.device("cpu"))
    log_prob = functools.partial(agent.policy_log_prob, bf16=bf16)

    def select():
        return schemes.select(
            "duo",
            buffer,
            ensemble,
            args.batch,
            50,
            np.random.default_rng(1),
            log_prob=log_prob,
        )

    uncached, _ = timed(select, args.repeats)  # the ensemble runs on the pool's segments
    relabel_time, _ = timed(lambda: buffer.relabel(ensemble.predict_members), args.repeats)
    whole, chosen = timed(select, args.repeats)  # as in training: member rewards from the last relabel
    o_time, _ = timed(lambda: schemes.trajectory_log_likelihoods(buffer, starts, lengths, log_prob), args.repeats)
    o_time_fp32, _ = timed(
        lambda: schemes.trajectory_log_likelihoods(buffer, starts, lengths, agent.policy_log_prob), args.repeats
    )
    pool_inputs = buffer.segment_inputs(rng.integers(0, steps - 50, size=2 * 10 * args.batch), 50)
    predict_time, _ = timed(lambda: ensemble.segment_step_rewards(pool_inputs), args.repeats)
    differences = rng.normal(size=(2 * args.batch, 50))
    kmeans_time, clusters = timed(lambda: diversity.representatives(differences, args.batch, seed=0), args.repeats)
    print(
        f"DUO selection, pool {10 * args.batch} pairs of 50 steps, ensemble of 3, "
        f"{args.episodes} trajectories ({steps} steps), {args.threads} thread(s); medians of {args.repeats}"
    )
    print(f"  whole selection                 {whole * 1000:8.1f} ms  ({len(chosen.first)} queries asked)")
    print(
        f"  (without the buffer's member rewards {uncached * 1000:.1f} ms; the relabel that keeps them, "
        f"done after every fit anyway, {relabel_time * 1000:.1f} ms)"
    )
    print(
        f"  xi_O: log pi over {steps} steps  {o_time * 1000:8.1f} ms  "
        f"({'bf16 MLP' if bf16 else 'float32, no fast bf16 here'}; float32 {o_time_fp32 * 1000:.1f} ms)"
    )
    print(f"  ensemble on {2 * 10 * args.batch} segments        {predict_time * 1000:8.1f} ms")
    print(f"  xi_D: k-means K=1..{args.batch} on {2 * args.batch}x50  {kmeans_time * 1000:8.1f} ms  (K = {clusters.k})")
    print(f"aim: under 500 ms -> {'met' if whole < 0.5 else 'not met'}")


if __name__ == "__main__":
    main()
