"""`make bench-methods`: what SURF's, RUNE's and MRN's mechanisms cost on this machine (issue 37).

At the `cpu` preset's sizes on walker_walk's dimensions (obs 24, action 6), one thread, float32,
each measured side by side with what it adds to or replaces, alternating, `--repeats` times
(medians; the ratio is the figure to quote, the machine's load moves both sides alike):

- a reward fit on 100 labels: PEBBLE's (50 epochs, no early stop) against SURF's at the fair
  profile's multiplier (ceil(50 x 100 / 128) = 40 steps, 4 x 128 unlabelled pairs per member per
  step, of 10,000 kept), and SURF's own walker multiplier (1000: 782 steps) projected from its
  per-step time;
- one SAC update against MRN's bi-level step (the unrolled critic step, its second-order
  backward into the reward ensemble) with the SAC update that follows it and the relabel of a
  20,000-step buffer after it; and what that adds over a run (bi-level steps every 100 env steps
  while the budget lasts: 80 for a scheme that spends it by 13k steps, about 300 for DUO's ~35k);
- RUNE's bonus: a batch with the members' spread against one without.

Prints a table and writes benchmarks/results/methods.txt.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from trainer import mrn  # noqa: E402
from trainer.buffer import ReplayBuffer  # noqa: E402
from trainer.config import preset  # noqa: E402
from trainer.loop import _cpu_model  # noqa: E402
from trainer.reward_model import RewardConfig, RewardEnsemble  # noqa: E402
from trainer.sac import SAC  # noqa: E402
from trainer.surf import fit_surf  # noqa: E402

OBS, ACT = 24, 6
RESULT = ROOT / "benchmarks" / "results" / "methods.txt"


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    config = preset("cpu", "walker_walk", "duo")
    device = torch.device("cpu")
    dim, segment, padded = OBS + ACT, config.reward.segment_length, config.reward.segment_length + 10
    labels = 100

    def pairs(n: int, length: int) -> tuple[np.ndarray, np.ndarray]:
        return (
            rng.normal(size=(n, length, dim)).astype(np.float32),
            rng.normal(size=(n, length, dim)).astype(np.float32),
        )

    first, second = pairs(labels, segment)
    targets = rng.integers(0, 2, labels).astype(np.float64)
    surf_first, surf_second = pairs(labels, padded)
    unlabelled_first, unlabelled_second = pairs(10_000, padded)
    pebble = RewardEnsemble(dim, RewardConfig(max_epochs=50, accuracy_stop=2.0), device)  # no early stop: 50 epochs
    surf_model = RewardEnsemble(dim, config.reward, device)
    surf = config.surf

    def surf_fit(multiplier: int):
        return fit_surf(
            surf_model,
            surf_first,
            surf_second,
            targets,
            lambda i: (unlabelled_first[i], unlabelled_second[i]),
            10_000,
            segment_length=segment,
            window=surf.window,
            threshold=surf.threshold,
            mu=surf.mu,
            lambda_u=surf.lambda_u,
            crop_range=surf.crop_range,
            update_multiplier=multiplier,
            rng=rng,
        )

    surf_steps = math.ceil(surf.update_multiplier * labels / config.reward.batch_size)
    own_steps = math.ceil(1000 * labels / config.reward.batch_size)
    fits = {"pebble": [], "surf": []}
    for _ in range(args.repeats):
        fits["pebble"].append(timed(lambda: pebble.fit(first, second, targets, rng)))
        fits["surf"].append(timed(lambda: surf_fit(surf.update_multiplier)))

    agent = SAC(OBS, ACT, config.sac.__class__(**{**config.sac.__dict__, "bf16": False}), device)
    ensemble = RewardEnsemble(dim, config.reward, device)
    buffer = ReplayBuffer(20_000, OBS, ACT, 1, reward_members=3)
    for _ in range(20_000):
        buffer.add(rng.normal(size=OBS), rng.uniform(-1, 1, ACT), 0.0, 0.0, rng.normal(size=OBS), False, np.zeros(1))
    buffer.relabel(ensemble.predict_members)
    latest = [torch.as_tensor(x[-20:, 0]) for x in (first, second)]
    latest_targets = torch.as_tensor(targets[-20:], dtype=torch.float32)
    updates = {"sac": [], "mrn": [], "sac_rune": []}
    batches = 50
    for _ in range(args.repeats):
        sample = lambda weight=0.0: buffer.sample(config.sac.batch_size, rng, device, spread_weight=weight)  # noqa: E731
        updates["sac"].append(timed(lambda: [agent.update(sample()) for _ in range(batches)]) / batches)
        updates["sac_rune"].append(timed(lambda: [agent.update(sample(0.04)) for _ in range(batches)]) / batches)

        def meta_step():
            batch = sample()
            mrn.bilevel_update(agent, ensemble, batch, *latest, latest_targets, config.mrn.outer_weight)
            agent.update(batch)
            buffer.relabel(ensemble.predict_members)

        updates["mrn"].append(timed(lambda: [meta_step() for _ in range(5)]) / 5)

    med = {k: statistics.median(v) for k, v in {**fits, **updates}.items()}
    surf_per_step = med["surf"] / surf_steps
    lines = [
        f"host: {_cpu_model()}, torch {torch.__version__}, 1 thread, float32, medians of {args.repeats}",
        "| what | seconds | ratio |",
        "| --- | --- | --- |",
        f"| PEBBLE reward fit, 100 labels, 50 epochs | {med['pebble']:.2f} | 1 |",
        f"| SURF fit, 100 labels, multiplier {surf.update_multiplier} ({surf_steps} steps) | {med['surf']:.2f} | "
        f"{med['surf'] / med['pebble']:.1f}x PEBBLE's |",
        f"| SURF fit, 100 labels, SURF's walker multiplier 1000 ({own_steps} steps), projected | "
        f"{surf_per_step * own_steps:.0f} | {surf_per_step * own_steps / med['pebble']:.0f}x PEBBLE's |",
        f"| one SAC update (batch {config.sac.batch_size}, 2x{config.sac.hidden_dim}) | {med['sac']:.4f} | 1 |",
        f"| one SAC update with RUNE's bonus | {med['sac_rune']:.4f} | {med['sac_rune'] / med['sac']:.2f}x |",
        f"| MRN bi-level step + the SAC update + relabel of 20k steps | {med['mrn']:.3f} | "
        f"{med['mrn'] / med['sac']:.0f}x a SAC update |",
        f"| MRN per run: 80 bi-level steps (20 a session) / about 300 (DUO's pace) | "
        f"{80 * (med['mrn'] - med['sac']):.0f} / {300 * (med['mrn'] - med['sac']):.0f} | extra seconds |",
    ]
    text = "\n".join(lines)
    print(text)
    RESULT.write_text(text + "\n")


if __name__ == "__main__":
    main()
