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
        "MlpPolicy", gym_env(ENV, seed), learning_rate=sac.actor_lr, buffer_size=100_000,
        learning_starts=learning_starts, batch_size=sac.batch_size, tau=sac.tau, gamma=sac.discount,
        train_freq=1, gradient_steps=1, policy_kwargs={"net_arch": [sac.hidden_dim] * sac.hidden_depth},
        device="cpu", seed=seed, verbose=0,
    )


def our_trainer(steps: int, out: Path, random_steps: int = 1000) -> Trainer:
    config = replace(preset("cpu", ENV), scheme="sac", steps=steps, random_steps=random_steps, threads=1)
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
        if which == "ours":
            runs = [our_trainer(n, Path(tmp) / str(i), random_steps)
                    for i, n in enumerate((random_steps, random_steps + learning_steps))]
            learn = [lambda t=t: t.run(progress=False) for t in runs]
        else:
            runs = [sb3_agent(0, random_steps) for _ in range(2)]
            learn = [lambda a=runs[0]: a.learn(random_steps), lambda a=runs[1]: a.learn(random_steps + learning_steps)]
        random_part, total = timed(learn[0]), timed(learn[1])  # agents built before the clock starts
    return learning_steps / max(total - random_part, 1e-9)


def our_update_fn():
    trainer = our_trainer(2000, Path(tempfile.mkdtemp()))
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


def matmul_gflops(rows: int, width: int, repeats: int = 200) -> float:
    """FLOP rate of a chain of [rows x width] @ [width x width] products on this thread."""
    x = torch.randn(rows, width)
    weights = [torch.randn(width, width) / width**0.5 for _ in range(8)]

    def chain():
        y = x
        for w in weights:
            y = y @ w
        return y

    ms = median_ms(chain, repeats, warmup=20)
    return 8 * 2 * rows * width * width / (ms / 1000) / 1e9


def compare(repeats: int = 3, learning_steps: int = 3000, random_steps: int = 1000,
            update_repeats: int = 300) -> dict:
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    loops = {"ours": [], "sb3": []}
    for _ in range(repeats):  # alternating, so that drift in the machine hits both alike
        for which in loops:
            loops[which].append(loop_steps_per_s(which, learning_steps, random_steps))
    ours_update, trainer = our_update_fn()
    sb3_update = sb3_update_fn()
    updates = {"ours": [], "sb3": []}
    for _ in range(repeats):
        torch.set_flush_denormal(True)  # our trainer runs above cleared it
        updates["ours"].append(median_ms(ours_update, update_repeats, warmup=20))
        updates["sb3"].append(median_ms(sb3_update, update_repeats, warmup=20))
    flops = {"ours": update_flops(ours_update), "sb3": update_flops(sb3_update)}
    rate = matmul_gflops(trainer.config.sac.batch_size, trainer.config.sac.hidden_dim)
    result = {
        "loop_steps_per_s": {k: statistics.median(v) for k, v in loops.items()},
        "loop_trials": loops,
        "update_ms": {k: statistics.median(v) for k, v in updates.items()},
        "update_trials_ms": updates,
        "update_mflop": {k: v / 1e6 for k, v in flops.items()},
        "matmul_gflops": rate,
        "floor_ms": {k: v / (rate * 1e9) * 1000 for k, v in flops.items()},
    }
    result["loop_ratio"] = result["loop_steps_per_s"]["ours"] / result["loop_steps_per_s"]["sb3"]
    result["update_ratio"] = result["update_ms"]["sb3"] / result["update_ms"]["ours"]
    return result


def report(result: dict) -> str:
    loop, upd = result["loop_steps_per_s"], result["update_ms"]
    lines = [
        "this trainer's SAC beside Stable-Baselines3's (walker_walk, 2x256, batch 256, 1 thread, medians)",
        f"{'':<28}{'ours':>10}{'SB3':>10}{'ratio':>8}",
        f"{'whole loop, env steps/s':<28}{loop['ours']:>10.1f}{loop['sb3']:>10.1f}{result['loop_ratio']:>7.2f}x",
        f"{'update, ms':<28}{upd['ours']:>10.2f}{upd['sb3']:>10.2f}{result['update_ratio']:>7.2f}x",
        f"{'updates/s':<28}{1000 / upd['ours']:>10.1f}{1000 / upd['sb3']:>10.1f}",
        f"{'update, MFLOP (matmuls)':<28}{result['update_mflop']['ours']:>10.0f}{result['update_mflop']['sb3']:>10.0f}",
        f"{'floor, ms':<28}{result['floor_ms']['ours']:>10.2f}{result['floor_ms']['sb3']:>10.2f}",
        f"{'update / floor':<28}{upd['ours'] / result['floor_ms']['ours']:>9.1f}x{upd['sb3'] / result['floor_ms']['sb3']:>9.1f}x",
        f"floor: the update's matrix-product FLOPs at the {result['matmul_gflops']:.0f} GFLOP/s this thread reaches on "
        f"[256 x 256] @ [256 x 256] products alone (the thin first and last layers run slower: a lower bound)",
    ]
    return "\n".join(lines)
