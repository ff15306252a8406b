"""Run configuration: frozen dataclasses, and the two named presets `cpu` and `gpu`.

`gpu` is BPref's setting (facts read from its code): SAC with 2x1024 networks and batch 1024
(lr 5e-4 on walker and cheetah, 1e-4 on quadruped); Meta-World 3x256, batch 512, lr 3e-4;
1000 random steps, then 9000 steps of unsupervised pre-training.

`tiny` exists for tests: every phase of a run within seconds.

`cpu` is sized for a 2-core machine (docs/training.md, "Presets"): 2x256 networks with
batch 256 (one update ~8 ms instead of ~250 ms), shorter pre-training, and evaluation every
5000 steps. Measured choices are in docs/benchmarks/trainer.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

from .envs import is_metaworld
from .queries.schemes import METHOD_SCHEMES, SCHEMES
from .reward_model import RewardConfig
from .sac import SACConfig

Preset = Literal["cpu", "gpu"]
TRAIN_SCHEMES = ("sac", *SCHEMES)


@dataclass(frozen=True)
class SurfConfig:
    """SURF (Park et al. 2022; alinlab/SURF): semi-supervised reward learning with temporal crops.

    Queries are cut `window` steps longer on each side than the segment the teacher judges; each
    session adds `unlabelled_ratio` x (queries asked) uniform unlabelled pairs; every reward
    gradient step takes a labelled batch and `mu` x as many unlabelled pairs, pseudo-labels those
    a member is at least `threshold` sure of, and trains on crops of `segment_length` +- `crop_range`
    steps. Gradient steps per fit: ceil(`update_multiplier` x labels / batch), no early stop.
    Defaults are SURF's walker_walk command; `update_multiplier` is the fair profile's (the
    training docs say why)."""

    enabled: bool = False
    threshold: float = 0.99
    mu: int = 4
    unlabelled_ratio: int = 100
    lambda_u: float = 1.0
    window: int = 5
    crop_range: int = 5
    update_multiplier: int = 50


@dataclass(frozen=True)
class RuneConfig:
    """RUNE (Liang et al. 2022; rll-research/rune): the critic's target adds beta_t times the
    ensemble's per-step reward std, beta_t = beta_init (1 - beta_decay)^t in the global env step.
    `beta_decay` is RUNE's 1e-5 per step scaled by its session spacing over ours (10,000 / 2,000),
    so that the bonus has decayed as far after each session as RUNE's does (the training docs)."""

    enabled: bool = False
    beta_init: float = 0.05
    beta_decay: float = 5e-5


@dataclass(frozen=True)
class MrnConfig:
    """MRN (Liu et al. 2022; RyanLiu112/MRN): every `every_steps` env steps while the budget lasts,
    a bi-level step replaces SAC's update: the reward is moved so that the critic after one
    unrolled SGD step orders the latest session's labelled pairs (by Q of each segment's first
    step) as the labels do, with weight `outer_weight`. `every_steps` is MRN's walker 1000 per
    20,000-step session spacing, at ours (2,000): 100."""

    enabled: bool = False
    every_steps: int = 100
    outer_weight: float = 0.1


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
    # a hidden objective in the task reward's place (trainer/objectives.py): the scripted teacher
    # judges by it, the evaluation scores it, and the learned reward sees it only through labels
    objective: str | None = None
    # the reward-learning mechanism measured on rollouts that never enter the buffer: the
    # evaluation episodes plus this many stochastic episodes of the current policy
    heldout_episodes: int = 5
    sac: SACConfig = field(default_factory=SACConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    # the paper's other baselines' mechanisms, each composable with any query scheme
    surf: SurfConfig = field(default_factory=SurfConfig)
    rune: RuneConfig = field(default_factory=RuneConfig)
    mrn: MrnConfig = field(default_factory=MrnConfig)

    @property
    def uses_feedback(self) -> bool:
        return self.scheme != "sac"

    @property
    def selection_scheme(self) -> str:
        """The query selection the scheme uses: `surf`, `rune` and `mrn` ask as their code does,
        by ensemble disagreement (their run commands' feed_type 1)."""
        return "disagreement" if self.scheme in METHOD_SCHEMES else self.scheme

    @property
    def method(self) -> str:
        """The scheme and the mechanisms composed with it, e.g. `duo+surf`."""
        extras = [name for name in METHOD_SCHEMES if getattr(self, name).enabled and name != self.scheme]
        return "+".join([self.scheme, *extras])

    @property
    def query_length(self) -> int:
        """Steps of a query's stored segments: SURF pads the judged segment by its window on each side."""
        return self.reward.segment_length + (2 * self.surf.window if self.surf.enabled else 0)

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
        if self.objective is not None:
            from .objectives import objective_for

            objective_for(self.objective, self.env)  # a clear error for an unknown or mismatched one
        if not self.task_reward and not self.uses_feedback:
            raise ValueError("scheme sac trains on the task's reward: a run with no task reward needs a query scheme")
        if not 0.0 <= self.hybrid_replay_fraction <= 1.0 or self.hybrid_replay_episodes < 1:
            raise ValueError("hybrid_replay_fraction must be in [0, 1] and hybrid_replay_episodes >= 1")
        if (self.surf.enabled or self.rune.enabled or self.mrn.enabled) and not self.uses_feedback:
            raise ValueError("--surf, --rune and --mrn change how a reward is learnt from labels: scheme sac has none")
        if self.surf.enabled and not (
            0.5 <= self.surf.threshold <= 1.0
            and self.surf.mu >= 1
            and self.surf.unlabelled_ratio >= 0
            and self.surf.window >= 0
            and 0 <= self.surf.crop_range <= self.reward.segment_length // 2
            and self.surf.update_multiplier >= 1
        ):
            raise ValueError(
                "SURF needs threshold in [0.5, 1], mu >= 1, unlabelled_ratio >= 0, window >= 0, "
                "crop_range in [0, segment_length / 2] and update_multiplier >= 1"
            )
        if self.rune.enabled and (self.rune.beta_init < 0 or not 0 <= self.rune.beta_decay < 1):
            raise ValueError("RUNE needs beta_init >= 0 and beta_decay in [0, 1)")
        if self.rune.enabled and self.reward.ensemble_size < 2:
            raise ValueError("RUNE's bonus is the reward ensemble's spread: it needs at least 2 members")
        if self.mrn.enabled and (self.mrn.every_steps < 1 or self.mrn.outer_weight < 0):
            raise ValueError("MRN needs every_steps >= 1 and outer_weight >= 0")
        return self


def preset(name: str, env: str, scheme: str | None = None) -> TrainConfig:
    """The named preset for an environment (and a scheme, which may bring settings of its own:
    qpa's); override fields with `dataclasses.replace`."""
    config = _preset(name, env)
    if scheme is None:
        return config
    config = replace(config, scheme=scheme)
    if scheme in METHOD_SCHEMES:  # the named baseline is its mechanism with its own selection
        config = with_methods(config, **{scheme: True})
    return with_qpa_settings(config) if scheme == "qpa" else config


def with_methods(config: TrainConfig, surf: bool = False, rune: bool = False, mrn: bool = False) -> TrainConfig:
    """`config` with SURF's, RUNE's and/or MRN's mechanism switched on (composed with its scheme).

    RUNE's bonus is the spread of a reward ensemble, so with QPA's single network it brings RUNE's
    own three members. With SURF, SURF's fit (its crops and pseudo-labels) replaces the scheme's
    (QPA's crop-repeated one)."""
    reward = config.reward
    if (rune or config.rune.enabled) and reward.ensemble_size < 2:
        reward = replace(reward, ensemble_size=3)
    return replace(
        config,
        reward=reward,
        surf=replace(config.surf, enabled=config.surf.enabled or surf),
        rune=replace(config.rune, enabled=config.rune.enabled or rune),
        mrn=replace(config.mrn, enabled=config.mrn.enabled or mrn),
    )


def with_qpa_settings(config: TrainConfig) -> TrainConfig:
    """QPA's own settings (huxiao09/QPA's code, for DMC): queries uniform from the last 10
    episodes, hybrid replay of half of every SAC batch from the last 10 episodes while the budget
    lasts, one reward network, temporal-crop augmentation x20 on dm_control (not Meta-World),
    reward training until 0.98 accuracy (0.97 on Meta-World, as its Meta-World scripts); a
    Gymnasium task (MuJoCo locomotion, like dm_control's) gets dm_control's settings. The
    run's budget, sessions, networks and reward epochs stay the preset's (see docs/training.md's QPA
    paragraph for where that departs from QPA's scripts)."""
    metaworld = is_metaworld(config.env)
    reward = replace(
        config.reward, ensemble_size=1, accuracy_stop=0.97 if metaworld else 0.98, crop_repeats=0 if metaworld else 20
    )
    return replace(config, recent_episodes=10, hybrid_replay_fraction=0.5, hybrid_replay_episodes=10, reward=reward)


def _preset(name: str, env: str) -> TrainConfig:
    if name == "gpu":
        if is_metaworld(env):
            sac = SACConfig(hidden_dim=256, hidden_depth=3, batch_size=512, actor_lr=3e-4, critic_lr=3e-4)
        else:
            lr = 1e-4 if env.startswith("quadruped") else 5e-4
            sac = SACConfig(hidden_dim=1024, hidden_depth=2, batch_size=1024, actor_lr=lr, critic_lr=lr)
        return TrainConfig(env=env, sac=sac, device="auto")
    if name == "cpu":
        sac = SACConfig(
            hidden_dim=256, hidden_depth=2, batch_size=256, actor_lr=5e-4, critic_lr=5e-4, bf16=None, fused_adam=True
        )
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
            heldout_episodes=1,  # five would be 5 of a test run's 7 rollouts at each evaluation
            checkpoint_every_steps=1000,
            device="cpu",
            threads=1,
            sac=SACConfig(hidden_dim=64, hidden_depth=2, batch_size=64),
            reward=RewardConfig(hidden_dim=64, max_epochs=20, segment_length=25),
        )
    raise ValueError(f"unknown preset {name!r}; choose cpu, gpu or tiny")


def with_overrides(config: TrainConfig, **overrides) -> TrainConfig:
    return replace(config, **{k: v for k, v in overrides.items() if v is not None}).validate()
