"""Run configuration: frozen dataclasses, and the two named presets `cpu` and `gpu`.

`gpu` is BPref's setting (facts read from its code): SAC with 2x1024 networks and batch 1024
(lr 5e-4 on walker and cheetah, 1e-4 on quadruped); Meta-World 3x256, batch 512, lr 3e-4;
1000 random steps, then 9000 steps of unsupervised pre-training.

`tiny` exists for tests: every phase of a run within seconds.

`cpu` is sized for a 2-core machine (see README, "The cpu profile"): 2x256 networks with
batch 256 (one update ~8 ms instead of ~250 ms), shorter pre-training, and evaluation every
5000 steps. Measured choices are in the README.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

from .queries.schemes import SCHEMES
from .reward_model import RewardConfig
from .sac import SACConfig

Preset = Literal["cpu", "gpu"]
TRAIN_SCHEMES = ("sac", *SCHEMES)


@dataclass(frozen=True)
class TrainConfig:
    env: str = "walker_walk"
    scheme: str = "entropy"  # "sac" trains on the true reward (the upper bound), no queries
    teacher: str = "oracle"
    budget: int = 100  # queries over the whole run (BPref's max_feedback)
    queries_per_session: int = 10  # BPref's reward_batch
    session_every_steps: int = 5000  # BPref's num_interact
    steps: int = 100_000
    seed: int = 0
    random_steps: int = 1000
    pretrain_steps: int = 9000
    reset_update_steps: int = 100
    update_every_steps: int = 1  # one SAC update every n env steps
    knn_k: int = 5
    recent_episodes: int = 100  # the window uniform, disagreement, entropy (and qpa) draw segments from
    # QPA's hybrid experience replay: this fraction of every SAC batch comes from the last
    # `hybrid_replay_episodes` episodes while the budget is not spent (0: plain replay)
    hybrid_replay_fraction: float = 0.0
    hybrid_replay_episodes: int = 10
    pool_multiplier: int = 10
    onpolicy_bf16: bool | None = None  # DUO's log pi under bf16 autocast; None: where the hardware has fast bf16
    eval_every_steps: int = 10_000
    eval_episodes: int = 10
    checkpoint_every_steps: int = 10_000
    device: str = "auto"
    threads: int | None = None
    # False: a behaviour taught with no reward (the paper's user study): people label through the
    # service, and the task's reward goes nowhere they would not have it (no true rewards sent,
    # no true-return or on-policy-accuracy figures); evaluation is by video and the learned return
    task_reward: bool = True
    sac: SACConfig = field(default_factory=SACConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)

    @property
    def uses_feedback(self) -> bool:
        return self.scheme != "sac"

    @property
    def feedback_starts_at(self) -> int:
        return self.random_steps + self.pretrain_steps

    def validate(self) -> TrainConfig:
        if self.scheme not in TRAIN_SCHEMES:
            raise ValueError(f"unknown scheme {self.scheme!r}; choose from {', '.join(TRAIN_SCHEMES)}")
        if self.budget < 0 or self.queries_per_session < 1 or self.session_every_steps < 1:
            raise ValueError("budget must be >= 0, queries_per_session and session_every_steps >= 1")
        if self.steps < 1 or self.random_steps < 0 or self.pretrain_steps < 0:
            raise ValueError("steps must be >= 1; random_steps and pretrain_steps >= 0")
        if not self.task_reward and not self.uses_feedback:
            raise ValueError("scheme sac trains on the task's reward: a run with no task reward needs a query scheme")
        if not 0.0 <= self.hybrid_replay_fraction <= 1.0 or self.hybrid_replay_episodes < 1:
            raise ValueError("hybrid_replay_fraction must be in [0, 1] and hybrid_replay_episodes >= 1")
        return self


def _is_metaworld(env: str) -> bool:
    return "-" in env


def preset(name: str, env: str, scheme: str | None = None) -> TrainConfig:
    """The named preset for an environment (and a scheme, which may bring settings of its own:
    qpa's); override fields with `dataclasses.replace`."""
    config = _preset(name, env)
    if scheme is None:
        return config
    config = replace(config, scheme=scheme)
    return with_qpa_settings(config) if scheme == "qpa" else config


def with_qpa_settings(config: TrainConfig) -> TrainConfig:
    """QPA's own settings (huxiao09/QPA's code, for DMC): queries uniform from the last 10
    episodes, hybrid replay of half of every SAC batch from the last 10 episodes while the budget
    lasts, one reward network, temporal-crop augmentation x20 on dm_control (not Meta-World),
    reward training until 0.98 accuracy (0.97 on Meta-World, as its Meta-World scripts). The
    run's budget, sessions, networks and reward epochs stay the preset's (see the README's QPA
    section for where that departs from QPA's scripts)."""
    metaworld = _is_metaworld(config.env)
    reward = replace(config.reward, ensemble_size=1, accuracy_stop=0.97 if metaworld else 0.98,
                     crop_repeats=0 if metaworld else 20)
    return replace(config, recent_episodes=10, hybrid_replay_fraction=0.5, hybrid_replay_episodes=10, reward=reward)


def _preset(name: str, env: str) -> TrainConfig:
    if name == "gpu":
        if _is_metaworld(env):
            sac = SACConfig(hidden_dim=256, hidden_depth=3, batch_size=512, actor_lr=3e-4, critic_lr=3e-4)
        else:
            lr = 1e-4 if env.startswith("quadruped") else 5e-4
            sac = SACConfig(hidden_dim=1024, hidden_depth=2, batch_size=1024, actor_lr=lr, critic_lr=lr)
        return TrainConfig(env=env, sac=sac, device="auto")
    if name == "cpu":
        sac = SACConfig(hidden_dim=256, hidden_depth=2, batch_size=256, actor_lr=5e-4, critic_lr=5e-4,
                        bf16=None, fused_adam=True)
        return TrainConfig(
            env=env,
            steps=60_000,
            random_steps=1000,
            pretrain_steps=4000,
            budget=400,
            queries_per_session=20,
            session_every_steps=2500,
            eval_every_steps=5000,
            eval_episodes=5,
            checkpoint_every_steps=5000,
            device="cpu",
            threads=1,
            sac=sac,
            reward=RewardConfig(max_epochs=50),
        )
    if name == "tiny":  # for tests and smoke runs: small networks, every phase within seconds
        return TrainConfig(
            env=env,
            steps=2000,
            random_steps=500,
            pretrain_steps=500,
            reset_update_steps=10,
            budget=30,
            queries_per_session=10,
            session_every_steps=300,
            eval_every_steps=1000,
            eval_episodes=1,
            checkpoint_every_steps=1000,
            device="cpu",
            threads=1,
            sac=SACConfig(hidden_dim=64, hidden_depth=2, batch_size=64),
            reward=RewardConfig(hidden_dim=64, max_epochs=20, segment_length=25),
        )
    raise ValueError(f"unknown preset {name!r}; choose cpu, gpu or tiny")


def with_overrides(config: TrainConfig, **overrides) -> TrainConfig:
    return replace(config, **{k: v for k, v in overrides.items() if v is not None}).validate()
