"""`make bench-trainer`, second half: this trainer's SAC beside Stable-Baselines3's, in one run.

Both learn walker_walk on the true reward with the `cpu` preset's sizes (two hidden layers of
256, batch 256, one gradient step per env step after 1000 random steps, one torch thread):

- the whole loop: env steps per second of `rlhf train --scheme sac` (trainer/loop.py's
  Trainer, evaluation and checkpoints left out) and of SB3's `SAC.learn` on the same task;
- the update alone: gradient updates per second on a filled buffer (ours `SAC.update` on a
  sampled batch, SB3's `SAC.train(gradient_steps=1)`);
- the floor: the matrix-product FLOPs of one update, counted by torch's FlopCounterMode (each
  side its own: SB3 does not freeze the critics for the actor's loss, so its backward pass also
  computes their weight gradients), over the FLOP rate this CPU reaches on a chain of
  [batch x 256] @ [256 x 256] products alone: the time one update would take if it did nothing
  but its matrix products at that speed.

Ours runs twice: as the `cpu` preset has it (bf16 autocast of the networks' passes and fused
Adam, where the CPU has fast bf16) and on its float32 path (`--no-bf16 --no-fused-adam`, what it
was before issue 15). The floor is given at the float32 rate for every side and, for the bf16
path, also at the bfloat16 rate it runs its products at.

The two SACs differ in small ways that are each project's defaults: BPref's (ours) updates the
target critics every second step and clamps log std to [-5, 2]; SB3 updates them every step.
Medians over `--repeats` alternating trials; run on an idle machine.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from bench_trainer import median_ms
from trainer.config import preset
from trainer.envs import make_env
from trainer.loop import Trainer

ENV = "walker_walk"


def gym_env(name: str, seed: int):
    """Our dm_control task as a gymnasium Env, for SB3."""
    import gymnasium as gym

    class Wrapped(gym.Env):
        def __init__(self) -> None:
            self.env = make_env(name, seed)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.env.obs_dim,), np.float32)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (self.env.action_dim,), np.float32)

        def reset(self, *, seed=None, options=None):
            return self.env.reset(), {}

        def step(self, action):
            r = self.env.step(action)
            return r.obs, r.reward, r.terminated, r.truncated, {}

    return Wrapped()


def sb3_agent(seed: int, learning_starts: int):
    from stable_baselines3 import SAC as SB3SAC

    sac = preset("cpu", ENV).sac
    return SB3SAC(
        "MlpPolicy",
        gym_env(ENV, seed),
        learning_rate=sac.actor_lr,
        buffer_size=100_000,
        learning_starts=learning_starts,
        batch_size=sac.batch_size,
        tau=sac.tau,
        gamma=sac.discount,
        train_freq=1,
        gradient_steps=1,
        policy_kwargs={"net_arch": [sac.hidden_dim] * sac.hidden_depth},
        device="cpu",
        seed=seed,
        verbose=0,
    )


FLOAT32 = {"bf16": False, "fused_adam": False}  # the path before issue 15: float32, per-tensor Adam
OURS = {"ours": {}, "ours-fp32": FLOAT32}  # the cpu preset as it is, and its float32 path


def our_trainer(steps: int, out: Path, random_steps: int = 1000, sac_overrides: dict | None = None) -> Trainer:
    config = replace(preset("cpu", ENV), scheme="sac", steps=steps, random_steps=random_steps, threads=1)
    if sac_overrides:
        config = replace(config, sac=replace(config.sac, **sac_overrides))
    out.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(config, out)
    trainer.evaluate = lambda: None  # the loop alone: no evaluation episodes, no checkpoints
    trainer.save_checkpoint = lambda: None
    return trainer


def loop_steps_per_s(which: str, learning_steps: int, random_steps: int) -> float:
    """Env steps per second over the learning part (after the random steps) of a fresh run."""

    def timed(run) -> float:
        torch.set_flush_denormal(True)  # as `rlhf train` runs (Trainer.run sets it, and clears it after)
        started = time.perf_counter()
        run()
        return time.perf_counter() - started

    with tempfile.TemporaryDirectory() as tmp:
        if which in OURS:
            runs = [
                our_trainer(n, Path(tmp) / str(i), random_steps, OURS[which])
                for i, n in enumerate((random_steps, random_steps + learning_steps))
            ]
            learn = [lambda t=t: t.run(progress=False) for t in runs]
        else:
            runs = [sb3_agent(0, random_steps) for _ in range(2)]
            learn = [lambda a=runs[0]: a.learn(random_steps), lambda a=runs[1]: a.learn(random_steps + learning_steps)]
        random_part, total = timed(learn[0]), timed(learn[1])  # agents built before the clock starts
    return learning_steps / max(total - random_part, 1e-9)


def our_update_fn(sac_overrides: dict | None = None):
    trainer = our_trainer(2000, Path(tempfile.mkdtemp()), sac_overrides=sac_overrides)
    obs = trainer.env.reset()
    rng = np.random.default_rng(0)
    for _ in range(2000):
        action = rng.uniform(-1, 1, trainer.env.action_dim).astype(np.float32)
        state = trainer.env.sim_state()
        r = trainer.env.step(action)
        trainer.buffer.add(obs, action, r.reward, r.reward, r.obs, r.terminated, state, None)
        obs = r.obs if not (r.terminated or r.truncated) else trainer.env.reset()
    batch_size = trainer.config.sac.batch_size

    def update():
        trainer.agent.update(trainer.buffer.sample(batch_size, rng, torch.device("cpu")))

    return update, trainer


def sb3_update_fn():
    agent = sb3_agent(0, 1000)
    agent.learn(2000)  # fills the buffer (and compiles nothing: SB3 is eager)

    def update():
        agent.train(gradient_steps=1, batch_size=agent.batch_size)

    return update


def update_flops(update) -> int:
    """Matrix-product FLOPs of one update (forward and backward), as torch counts them."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        update()
    return int(counter.get_total_flops())


def matmul_gflops(rows: int, width: int, repeats: int = 200, bf16: bool = False) -> float:
    """FLOP rate of a chain of [rows x width] @ [width x width] products on this thread (in
    bfloat16 under autocast with `bf16`, as the bf16 path runs them)."""
    x = torch.randn(rows, width)
    weights = [torch.randn(width, width) / width**0.5 for _ in range(8)]
    if bf16:
        x, weights = x.bfloat16(), [w.bfloat16() for w in weights]

    def chain():
        y = x
        for w in weights:
            y = y @ w
        return y

    ms = median_ms(chain, repeats, warmup=20)
    return 8 * 2 * rows * width * width / (ms / 1000) / 1e9


SIDES = ("ours", "ours-fp32", "sb3")


def compare(repeats: int = 3, learning_steps: int = 3000, random_steps: int = 1000, update_repeats: int = 300) -> dict:
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    loops = {side: [] for side in SIDES}
    for _ in range(repeats):  # alternating, so that drift in the machine hits every side alike
        for which in loops:
            loops[which].append(loop_steps_per_s(which, learning_steps, random_steps))
    update_fns = {which: our_update_fn(overrides) for which, overrides in OURS.items()}
    trainer = update_fns["ours"][1]
    update_fns = {which: fn for which, (fn, _) in update_fns.items()} | {"sb3": sb3_update_fn()}
    updates = {side: [] for side in SIDES}
    for _ in range(repeats):
        for which, fn in update_fns.items():
            torch.set_flush_denormal(True)  # our trainer runs above cleared it
            updates[which].append(median_ms(fn, update_repeats, warmup=20))
    flops = {which: update_flops(fn) for which, fn in update_fns.items()}
    sac = trainer.config.sac
    rate = matmul_gflops(sac.batch_size, sac.hidden_dim)
    rate_bf16 = matmul_gflops(sac.batch_size, sac.hidden_dim, bf16=True)
    rates = {"ours": rate_bf16 if trainer.agent.bf16 else rate, "ours-fp32": rate, "sb3": rate}
    result = {
        "bf16": trainer.agent.bf16,
        "loop_steps_per_s": {k: statistics.median(v) for k, v in loops.items()},
        "loop_trials": loops,
        "update_ms": {k: statistics.median(v) for k, v in updates.items()},
        "update_trials_ms": updates,
        "update_mflop": {k: v / 1e6 for k, v in flops.items()},
        "matmul_gflops": rate,
        "matmul_gflops_bf16": rate_bf16,
        "floor_ms": {k: v / (rates[k] * 1e9) * 1000 for k, v in flops.items()},  # at each side's own precision
        "floor_fp32_ms": {k: v / (rate * 1e9) * 1000 for k, v in flops.items()},
    }
    result["loop_ratio"] = result["loop_steps_per_s"]["ours"] / result["loop_steps_per_s"]["sb3"]
    result["update_ratio"] = result["update_ms"]["sb3"] / result["update_ms"]["ours"]
    result["loop_ratio_fp32"] = result["loop_steps_per_s"]["ours-fp32"] / result["loop_steps_per_s"]["sb3"]
    return result


def report(result: dict) -> str:
    loop, upd, floor, floor32 = (result[k] for k in ("loop_steps_per_s", "update_ms", "floor_ms", "floor_fp32_ms"))
    row = lambda name, values, f: f"{name:<30}" + "".join(f"{f(values[s]):>11}" for s in SIDES)  # noqa: E731
    ours_path = "bf16 autocast + fused Adam" if result["bf16"] else "float32 + fused Adam"
    lines = [
        "this trainer's SAC beside Stable-Baselines3's (walker_walk, 2x256, batch 256, 1 thread, medians)",
        f"ours: the cpu preset ({ours_path}); ours-fp32: --no-bf16 --no-fused-adam (the path before issue 15)",
        f"{'':<30}{'ours':>11}{'ours-fp32':>11}{'SB3':>11}",
        row("whole loop, env steps/s", loop, lambda v: f"{v:.1f}"),
        row("  ratio to SB3", {s: loop[s] / loop["sb3"] for s in SIDES}, lambda v: f"{v:.2f}x"),
        row("update, ms", upd, lambda v: f"{v:.2f}"),
        row("  SB3's time / this", {s: upd["sb3"] / upd[s] for s in SIDES}, lambda v: f"{v:.2f}x"),
        row("update, MFLOP (matmuls)", result["update_mflop"], lambda v: f"{v:.0f}"),
        row("floor at float32 rate, ms", floor32, lambda v: f"{v:.2f}"),
        row("update / float32 floor", {s: upd[s] / floor32[s] for s in SIDES}, lambda v: f"{v:.1f}x"),
        row("floor at own precision, ms", floor, lambda v: f"{v:.2f}"),
        row("update / own floor", {s: upd[s] / floor[s] for s in SIDES}, lambda v: f"{v:.1f}x"),
        f"floor: the update's matrix-product FLOPs at the rate this thread reaches on [256 x 256] @ [256 x 256] "
        f"products alone: {result['matmul_gflops']:.0f} GFLOP/s in float32, {result['matmul_gflops_bf16']:.0f} in "
        f"bfloat16 (the thin first and last layers run slower: a lower bound)",
    ]
    return "\n".join(lines)
