"""The PEBBLE loop: the one place that knows the order of the steps.

    1. random actions for `random_steps`;
    2. unsupervised pre-training: SAC on the k-NN state-entropy reward for `pretrain_steps`;
    3. first feedback session (uniform pairs), fit the reward ensemble, relabel the buffer,
       re-initialise the critics, `reset_update_steps` gradient steps;
    4. then SAC on the learned reward, with a feedback session every `session_every_steps`
       steps until the budget is spent: select pairs (the scheme), ask the label source,
       fit the ensemble on every label so far, relabel every stored transition.

`scheme="sac"` skips 2-4 and learns from the true reward: the upper bound.
Checkpoints are written between episodes; `resume=True` continues from the last one.

With a label source that answers whenever people get to it, a run keeps at most the source's
`max_unanswered` queries unanswered: a session that falls due at the cap is deferred (training
goes on with the labels it has, no budget is spent) and asked once answers have made room, with
at most as many queries as there is room for. A query asked long before its answer is no longer
on-policy, which is what DUO selects for.
"""

from __future__ import annotations

import csv
import functools
import json
import logging
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from . import checkpoint, diagnostics, mrn, rune, surf
from .buffer import ReplayBuffer
from .config import TrainConfig
from .envs import Env
from .labels import LabelDataset, LabelSource, PendingQuery, ScriptedTeacher, SessionContext
from .objectives import make_task_env
from .pretrain import RunningStd, state_entropy_reward
from .queries import schemes
from .queries.candidates import uniform_pairs
from .reward_model import RewardEnsemble
from .sac import SAC, fast_bf16
from .stopping import signals_held

log = logging.getLogger("rlhf.trainer.loop")

TRAIN_FIELDS = ["step", "episode", "return", "success", "queries", "labels", "reward_accuracy", "steps_per_s", "wall_s"]
EVAL_FIELDS = [
    "step",
    "eval_return",
    "eval_success",
    "queries",
    "labels",
    "reward_accuracy",
    "sessions",
    "onpolicy_accuracy",
    "onpolicy_rank_corr",
    "learned_return",
    "heldout_accuracy",
    "heldout_rank_corr",
]
ONPOLICY_PAIRS = 1000  # fresh pairs per evaluation for the on-policy reward diagnostic


@dataclass
class Counters:
    step: int = 0
    episode: int = 0
    queries: int = 0  # asked, counted against the budget
    labels: int = 0  # answers received (skips included)
    sessions: int = 0
    withdrawn: int = 0  # asked, then taken back by the service unseen (not counted in `queries`)
    sessions_deferred: int = 0  # sessions put off at the cap on unanswered queries
    deferring: bool = False  # a session is due and waits for room under the cap
    steps_since_session: int = 0
    next_query_key: int = 0
    reward_accuracy: float = math.nan
    next_eval_step: int = 0
    next_checkpoint_step: int = 0
    wall_s: float = 0.0  # seconds the trainer ran to reach this state, summed over its starts
    mrn_updates: int = 0  # MRN's bi-level steps so far
    mrn_s: float = 0.0  # seconds they took, with the relabel after each (what MRN costs a run)
    reward_fit_s: float = 0.0  # seconds in reward fits (PEBBLE's, or SURF's semi-supervised one)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class Trainer:
    def __init__(self, config: TrainConfig, out_dir: Path, label_source: LabelSource | None = None) -> None:
        self.config = config.validate()
        if not config.task_reward and label_source is None:
            raise ValueError(
                "a run with no task reward needs people's labels (a service label source): "
                "the in-process teacher judges by the task's reward"
            )
        self.out_dir = Path(out_dir)
        self.device = resolve_device(config.device)
        if config.threads:
            torch.set_num_threads(config.threads)
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.env: Env = make_task_env(config.env, config.seed, config.objective)
        input_dim = self.env.obs_dim + self.env.action_dim
        self.agent = SAC(self.env.obs_dim, self.env.action_dim, config.sac, self.device)
        self.ensemble = RewardEnsemble(input_dim, config.reward, self.device)
        self.buffer = ReplayBuffer(
            config.steps,
            self.env.obs_dim,
            self.env.action_dim,
            self.env.sim_state_dim,
            reward_members=config.reward.ensemble_size,
        )
        self.labels = LabelDataset(config.query_length, input_dim)
        # SURF's unlabelled pairs: the absolute start steps of their padded segments [U, 2] (the
        # buffer keeps every step of a run: its capacity is the run's length)
        self.unlabelled = np.zeros((0, 2), np.int64)
        self.label_source = label_source or ScriptedTeacher(config.teacher, np.random.default_rng([config.seed, 1]))
        self._tell_progress = getattr(self.label_source, "progress", None)
        bf16 = fast_bf16(self.device) if config.onpolicy_bf16 is None else config.onpolicy_bf16
        self.log_prob = functools.partial(self.agent.policy_log_prob, bf16=bf16)
        self.entropy_stats = RunningStd()
        self.counters = Counters(next_eval_step=0, next_checkpoint_step=config.checkpoint_every_steps)
        self.pending: dict[int, PendingQuery] = {}
        self._answers_outstanding = False  # since the last checkpoint (see _sessions_between_episodes)
        self.eval_rows: list[dict] = []
        self.train_rows: list[dict] = []

    # the loop

    def run(self, progress: bool = True) -> Counters:
        # Denormals slow CPU matmuls several-fold as weights shrink; flushing them is process-wide
        # state, so it is switched on for the run only.
        torch.set_flush_denormal(True)
        try:
            return self._run(progress)
        finally:
            torch.set_flush_denormal(False)

    def _run(self, progress: bool) -> Counters:
        config, c = self.config, self.counters
        bar = _progress(config.steps, c.step, progress)
        obs, episode_return, episode_success, started = None, 0.0, 0.0, time.monotonic()
        steps_at_start, clock = c.step, started
        while c.step < config.steps:
            if obs is None:  # between episodes: evaluate, (a session), checkpoint, reset
                if c.step >= c.next_eval_step:
                    self.evaluate()
                    c.next_eval_step += config.eval_every_steps
                asked = self._sessions_between_episodes() and self._session_if_due()
                if c.step >= c.next_checkpoint_step or asked:
                    if c.step >= c.next_checkpoint_step:  # saved with it: a resume does not save again
                        c.next_checkpoint_step += config.checkpoint_every_steps
                    self.save_checkpoint()
                obs, episode_return, episode_success = self.env.reset(), 0.0, 0.0

            if c.step < config.random_steps:
                action = self.rng.uniform(-1.0, 1.0, self.env.action_dim).astype(np.float32)
                pre_tanh = None
            else:
                action, pre_tanh = self.agent.act_with_pre_tanh(obs)

            if config.uses_feedback:
                if not self._sessions_between_episodes():
                    self._session_if_due()
                if c.sessions > 0:
                    c.steps_since_session += 1

            if c.step >= config.random_steps and c.step % config.update_every_steps == 0:
                batch = self._sac_batch()
                if config.uses_feedback and c.sessions == 0:  # unsupervised pre-training
                    observed = torch.as_tensor(self.buffer.obs[: self.buffer.size], device=self.device)
                    batch = batch._replace(
                        rewards=state_entropy_reward(batch.next_obs, observed, config.knn_k, self.entropy_stats)
                    )
                meta = self._mrn_due()
                if meta:  # MRN: the reward moves first, then SAC's update learns from the moved reward
                    batch = self._mrn_step(batch)
                self.agent.update(batch)
                if meta:
                    self.buffer.relabel(self.ensemble.predict_members)
                    c.mrn_s += time.perf_counter() - meta

            sim_state = self.env.sim_state()
            result = self.env.step(action)
            reward, members = result.reward, None
            if config.uses_feedback and c.sessions > 0:
                members = self.ensemble.predict_members(np.concatenate([obs, action])[None])[0]
                reward = float(members.mean())
            self.buffer.add(
                obs, action, reward, result.reward, result.obs, result.terminated, sim_state, members, pre_tanh
            )
            episode_return += result.reward
            episode_success = max(episode_success, result.success) if self.env.has_success else math.nan
            obs = result.obs
            c.step += 1
            bar.update(1)
            if self._tell_progress is not None:  # the service dates each answer by it
                self._tell_progress(c.step, self.agent.num_updates)

            if result.terminated or result.truncated:
                self.buffer.end_episode()
                if self.pending:  # answers that came after their session (people, or a timeout)
                    self.absorb_labels()
                c.episode += 1
                now = time.monotonic()
                c.wall_s, clock = c.wall_s + now - clock, now
                rate = (c.step - steps_at_start) / max(now - started, 1e-9)
                self._log_train(episode_return, episode_success, rate)
                bar.set_postfix(
                    ret=f"{episode_return:.0f}",
                    queries=f"{c.queries}/{config.budget}",
                    acc=f"{c.reward_accuracy:.2f}",
                    refresh=False,
                )
                obs = None
        if not self.eval_rows or self.eval_rows[-1]["step"] != c.step:  # a finished run resumed: evaluated already
            self.evaluate()
        self.save_checkpoint()
        bar.close()
        return c

    def _sac_batch(self):
        """A uniform batch, or QPA's hybrid one (part from the last episodes) while the budget lasts;
        with RUNE, the critic's bonus beta_t times the members' spread on each row."""
        config, c = self.config, self.counters
        spread_weight = 0.0
        if config.rune.enabled and c.sessions > 0:
            spread_weight = rune.bonus_weight(c.step, config.rune.beta_init, config.rune.beta_decay)
        if config.hybrid_replay_fraction > 0 and c.sessions > 0 and c.queries < config.budget:
            return self.buffer.sample_hybrid(
                config.sac.batch_size,
                self.rng,
                self.device,
                config.hybrid_replay_episodes,
                config.hybrid_replay_fraction,
                spread_weight,
            )
        return self.buffer.sample(config.sac.batch_size, self.rng, self.device, spread_weight)

    def _mrn_due(self) -> float:
        """MRN's bi-level step is due every `every_steps` env steps while the budget lasts (MRN's
        code: while total_feedback < max_feedback); returns the clock's reading then, else 0."""
        config, c = self.config, self.counters
        due = (
            config.mrn.enabled
            and c.sessions > 0
            and c.queries < config.budget
            and c.step % config.mrn.every_steps == 0
            and self._latest_labels() is not None
        )
        return time.perf_counter() if due else 0.0

    def _latest_labels(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """The first [s, a] of each segment of the latest session's labelled pairs (MRN's outer
        loss uses the most recent `reward_batch` labels), skips left out, and their targets."""
        keep = np.flatnonzero(~np.isnan(self.labels.answers[-self.config.queries_per_session :]))
        if len(keep) == 0:
            return None
        keep += max(0, len(self.labels) - self.config.queries_per_session)
        as_tensor = functools.partial(torch.as_tensor, dtype=torch.float32, device=self.device)
        return (
            as_tensor(self.labels.first[keep, 0]),
            as_tensor(self.labels.second[keep, 0]),
            as_tensor(self.labels.answers[keep]),
        )

    def _mrn_step(self, batch):
        """MRN's step on the reward (trainer/mrn.py); the batch comes back relabelled by the moved reward."""
        first, second, targets = self._latest_labels()
        mrn.bilevel_update(self.agent, self.ensemble, batch, first, second, targets, self.config.mrn.outer_weight)
        self.counters.mrn_updates += 1
        inputs = torch.cat([batch.obs, batch.actions], dim=-1)
        with torch.no_grad():
            rewards = self.ensemble.member_rewards(inputs).mean(0).unsqueeze(-1)
        return batch._replace(rewards=rewards)

    # feedback

    def _sessions_between_episodes(self) -> bool:
        """Whether sessions wait for an episode's end, with a checkpoint after each.

        Answers that come at moments of their own (people with --no-wait, or after a session's
        wait timed out) make a replay from a checkpoint differ from the first pass: a session
        asked after that checkpoint could not be asked again the same way on resume (the
        service refuses another batch under the same key). While such answers can come, a
        session falls at an episode's end and is checkpointed at once, so a resumed run never
        re-asks one. A scripted teacher answers within the session: sessions then keep their
        exact steps, as in PEBBLE."""
        return self.config.uses_feedback and (
            getattr(self.label_source, "asynchronous", False) or self._answers_outstanding
        )

    def _session_if_due(self) -> bool:
        """The first session once pre-training is over (it ends pre-training), then one every
        `session_every_steps` while the budget lasts; returns whether one took place."""
        config, c = self.config, self.counters
        if c.sessions == 0:
            if c.step < config.feedback_starts_at or not self.feedback_session(scheme="uniform"):
                return False  # (postponed until an episode has ended)
            self.agent.reset_critic()
            for _ in range(config.reset_update_steps):
                self.agent.update(self.buffer.sample(config.sac.batch_size, self.rng, self.device))
            return True
        if c.steps_since_session >= config.session_every_steps and c.queries < config.budget:
            if self._room() <= 0:
                if not c.deferring:
                    c.deferring, c.sessions_deferred = True, c.sessions_deferred + 1
                    log.info(
                        "step %d: session deferred, %d queries unanswered (the cap); training goes on",
                        c.step,
                        len(self.pending),
                    )
                return False
            return self.feedback_session(scheme=config.scheme)
        return False

    def _room(self) -> float:
        """How many more queries may be asked before the cap on unanswered ones (inf: no cap)."""
        cap = getattr(self.label_source, "max_unanswered", None)
        return math.inf if cap is None else cap - len(self.pending)

    def feedback_session(self, scheme: str) -> bool:
        """Select pairs, ask for labels, fit the ensemble on every label, relabel the buffer.

        Returns whether a session took place (none while the budget is spent or before the
        first episode has ended)."""
        config, c = self.config, self.counters
        # what the teacher judges; the stored (and selected) segments are longer by SURF's window
        length, stored, pad = config.reward.segment_length, config.query_length, config.surf.window
        pad = pad if config.surf.enabled else 0
        num = min(config.queries_per_session, config.budget - c.queries, self._room())
        starts, lengths = self.buffer.stored_episodes(min_length=stored)
        if num <= 0 or np.sum(lengths - stored + 1) < 2:  # no two different segments to set side by side yet
            return False
        selection = schemes.select(
            scheme,
            self.buffer,
            self.ensemble,
            num,
            stored,
            self.rng,
            recent_episodes=config.recent_episodes,
            pool_multiplier=config.pool_multiplier,
            log_prob=self.log_prob,
        )
        if len(selection.first) == 0:  # the scheme's window holds a single segment: next step, again
            log.warning("step %d: the %s window holds no two different segments; session put off", c.step, scheme)
            return False
        queries = []
        for first, second, record in zip(selection.first, selection.second, selection.records):
            first, second = int(first) + pad, int(second) + pad  # the judged part's first steps
            queries.append(
                PendingQuery(
                    key=c.next_query_key,
                    first_start=first,
                    second_start=second,
                    first_inputs=self.buffer.segment_inputs(np.array([first - pad]), stored)[0],
                    second_inputs=self.buffer.segment_inputs(np.array([second - pad]), stored)[0],
                    first_true_rewards=self.buffer.segment_true_rewards(np.array([first]), length)[0],
                    second_true_rewards=self.buffer.segment_true_rewards(np.array([second]), length)[0],
                    selection={**record, "session": c.sessions},
                    first_sim_states=self.buffer.segment_sim_states(first, length),
                    second_sim_states=self.buffer.segment_sim_states(second, length),
                )
            )
            c.next_query_key += 1
        if config.surf.enabled:  # SURF's unlabelled pairs of this session, uniform over the recent episodes
            starts, lengths = self.buffer.stored_episodes(last=config.recent_episodes, min_length=stored)
            pairs = uniform_pairs(starts, lengths, len(queries) * config.surf.unlabelled_ratio, stored, self.rng)
            self.unlabelled = np.concatenate([self.unlabelled, np.stack([pairs.first, pairs.second], axis=1)])
        self.pending.update((q.key, q) for q in queries)
        context = SessionContext(self._recent_step_reward(), length, c.step, self.agent.num_updates)
        self.label_source.submit(queries, context)
        c.queries += len(queries)
        c.sessions += 1
        if c.deferring:  # the time a session waited at the cap does not bring the next one sooner
            c.deferring, c.steps_since_session = False, 0
            log.info("step %d: deferred session asked (%d queries)", c.step, len(queries))
        else:  # what a session put off to the episode's end overran counts towards the next one
            c.steps_since_session = max(0, c.steps_since_session - config.session_every_steps)
        self._take_back_withdrawn()
        if not self.absorb_labels(wait=True) and c.sessions == 1:
            # No answer yet (people, --no-wait, a timeout): the buffer still holds the true rewards
            # it was filled with before feedback began, which SAC must not see. It learns from the
            # untrained ensemble until the first labels come.
            self.buffer.relabel(self.ensemble.predict_members)
        if self.pending:  # some answers will come later, whenever they come
            self._answers_outstanding = True
        return True

    def _take_back_withdrawn(self) -> None:
        """Queries the service withdrew (superseded before anyone was shown them) are no longer
        waited for, and the budget gets them back."""
        withdrawn = getattr(self.label_source, "withdrawn", None)
        for key in withdrawn() if withdrawn is not None else ():
            if self.pending.pop(key, None) is not None:
                self.counters.queries -= 1
                self.counters.withdrawn += 1

    def absorb_labels(self, wait: bool = False) -> bool:
        """Train on whatever answers have come in (`wait`: the source may block for them first);
        returns whether any came (and the ensemble was fitted and the buffer relabelled)."""
        collected = self.label_source.collect(wait=wait)
        answered = [(self.pending.pop(key), answer) for key, answer in collected if key in self.pending]
        if not answered:
            return False
        self.labels.add([q for q, _ in answered], [a for _, a in answered])
        self.counters.labels += len(answered)
        started = time.perf_counter()
        self.counters.reward_accuracy = self._fit_reward().accuracy
        self.counters.reward_fit_s += time.perf_counter() - started
        self.buffer.relabel(self.ensemble.predict_members)
        return True

    def _fit_reward(self):
        """PEBBLE's fit on every label, or SURF's semi-supervised one with its unlabelled pairs."""
        config = self.config
        if not config.surf.enabled:
            return self.ensemble.fit(self.labels.first, self.labels.second, self.labels.answers, self.rng)
        s, length = config.surf, config.query_length

        def unlabelled(index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            pairs = self.unlabelled[index.reshape(-1)]
            inputs = [self.buffer.segment_inputs(pairs[:, j], length) for j in (0, 1)]
            return tuple(x.reshape(*index.shape, *x.shape[1:]) for x in inputs)

        return surf.fit_surf(
            self.ensemble,
            self.labels.first,
            self.labels.second,
            self.labels.answers,
            unlabelled,
            len(self.unlabelled),
            segment_length=config.reward.segment_length,
            window=s.window,
            threshold=s.threshold,
            mu=s.mu,
            lambda_u=s.lambda_u,
            crop_range=s.crop_range,
            update_multiplier=s.update_multiplier,
            rng=self.rng,
        )

    def _recent_step_reward(self, episodes: int = 10) -> float:
        starts, lengths = self.buffer.stored_episodes(last=episodes)
        if len(starts) == 0:
            return 0.0
        rows = np.concatenate([self.buffer.rows(np.arange(s, s + n)) for s, n in zip(starts, lengths)])
        return float(self.buffer.true_rewards[rows].mean())

    # evaluation and logging

    def evaluate(self) -> dict:
        config, c = self.config, self.counters
        env = make_task_env(config.env, config.seed + 100_000 + c.step, config.objective)
        returns, successes, episodes = [], [], []
        # the first episode's simulator states, for the service's policy video (rendered by the
        # render worker, never here)
        video = getattr(self.label_source, "evaluation_video", None)
        states: list[np.ndarray] = []
        for episode in range(config.eval_episodes):
            total, success, inputs, rewards = _rollout(
                env,
                lambda obs: self.agent.act(obs, deterministic=True),
                states if video is not None and episode == 0 else None,
            )
            returns.append(total)
            successes.append(success)
            episodes.append((inputs, rewards))
        row = {
            "step": c.step,
            "eval_return": float(np.mean(returns)),
            "eval_success": float(np.mean(successes)),
            "queries": c.queries,
            "labels": c.labels,
            "reward_accuracy": c.reward_accuracy,
            "sessions": c.sessions,
            **self._onpolicy_reward_quality(episodes),
            **self._heldout_reward_quality(episodes),
            # the return under the learned reward (its own scale, not the task's): what a run
            # taught with no reward can show besides its videos
            "learned_return": (
                float(np.mean([self.ensemble.predict(inputs).sum() for inputs, _ in episodes]))
                if config.uses_feedback
                else math.nan
            ),
        }
        if not config.task_reward:  # figures from the task's reward mean nothing for the behaviour taught
            row.update(
                eval_return=math.nan,
                eval_success=math.nan,
                onpolicy_accuracy=math.nan,
                onpolicy_rank_corr=math.nan,
                heldout_accuracy=math.nan,
                heldout_rank_corr=math.nan,
            )
        self.eval_rows.append(row)
        _write_csv(self.out_dir / "eval.csv", EVAL_FIELDS, self.eval_rows)
        report = getattr(self.label_source, "report", None)
        if report is not None:  # the dashboard's learning curves
            report(c.step, {k: v for k, v in row.items() if k != "step"})
        if video is not None:
            video(c.step, c.queries, c.labels, np.asarray(states))
        return row

    def _onpolicy_reward_quality(self, eval_episodes: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
        """The reward's accuracy where the current policy goes (trainer/diagnostics.py): fresh pairs
        from this evaluation's episodes and the last as many training episodes."""
        config = self.config
        if not config.uses_feedback:
            return {"onpolicy_accuracy": math.nan, "onpolicy_rank_corr": math.nan}
        starts, lengths = self.buffer.stored_episodes(last=config.eval_episodes)
        training = [
            (self.buffer.segment_inputs(np.array([s]), n)[0], self.buffer.segment_true_rewards(np.array([s]), n)[0])
            for s, n in zip(starts, lengths)
        ]
        rng = np.random.default_rng([config.seed, 2, self.counters.step])  # its own: the run's draws are untouched
        return diagnostics.reward_quality(
            self.ensemble.predict, eval_episodes + training, config.reward.segment_length, ONPOLICY_PAIRS, rng
        )

    def heldout_pool(self, eval_episodes: list[tuple[np.ndarray, np.ndarray]]) -> list[tuple[np.ndarray, np.ndarray]]:
        """The held-out measure's episodes: this evaluation's, and `heldout_episodes` stochastic
        rollouts of the current policy in an environment and with noise of their own. None of them
        enters the buffer, so no labelled or candidate segment shares a transition with them, and
        the run's own draws (its env, numpy and torch streams) are untouched."""
        config, step = self.config, self.counters.step
        env = make_task_env(config.env, config.seed + 200_000 + step, config.objective)
        noise = torch.Generator(device=self.device).manual_seed(config.seed * 1_000_003 + step)
        act = functools.partial(self.agent.act, generator=noise)
        return list(eval_episodes) + [_rollout(env, act)[2:] for _ in range(config.heldout_episodes)]

    def _heldout_reward_quality(self, eval_episodes: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
        """The reward's accuracy and rank correlation on the held-out pool (heldout_pool)."""
        config = self.config
        if not config.uses_feedback or not config.task_reward:
            return {"heldout_accuracy": math.nan, "heldout_rank_corr": math.nan}
        rng = np.random.default_rng([config.seed, 3, self.counters.step])
        return diagnostics.reward_quality(
            self.ensemble.predict,
            self.heldout_pool(eval_episodes),
            config.reward.segment_length,
            ONPOLICY_PAIRS,
            rng,
            prefix="heldout",
        )

    def _log_train(self, episode_return: float, success: float, rate: float) -> None:
        c = self.counters
        self.train_rows.append(
            {
                "step": c.step,
                "episode": c.episode,
                "return": episode_return,
                "success": success,
                "queries": c.queries,
                "labels": c.labels,
                "reward_accuracy": c.reward_accuracy,
                "steps_per_s": round(rate, 1),
                "wall_s": round(c.wall_s, 1),
            }
        )
        _write_csv(self.out_dir / "train.csv", TRAIN_FIELDS, self.train_rows[-1:], append=True)

    # checkpoints

    def save_checkpoint(self) -> Path:
        """Everything a resumed run needs, written between episodes, atomically (a stop signal
        waits for the end)."""
        with signals_held():
            return self._save_checkpoint()

    def _save_checkpoint(self) -> Path:
        # from here on, answers can come outside a session only for queries unanswered now
        self._answers_outstanding = bool(self.pending)
        _, tmp, _ = checkpoint.folders(self.out_dir)
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        self.buffer.save(tmp / "buffer.npz")
        torch.save(
            {
                "config": asdict(self.config),
                "counters": asdict(self.counters),
                "agent": self.agent.state_dict(),
                "ensemble": self.ensemble.state_dict(),
                "labels": self.labels.state(),
                "pending": self.pending,
                "entropy_stats": self.entropy_stats.state_dict(),
                "rng": self.rng.bit_generator.state,
                "label_source": self.label_source.state_dict() if hasattr(self.label_source, "state_dict") else None,
                "unlabelled": self.unlabelled,
                "torch_rng": torch.get_rng_state(),
                "cuda_rng": torch.cuda.get_rng_state_all() if self.device.type == "cuda" else None,
                "env_rng": self.env.rng_state(),
                "eval_rows": self.eval_rows,
                "train_rows": self.train_rows,
            },
            tmp / f"{checkpoint.STATE}.part",
        )
        os.replace(tmp / f"{checkpoint.STATE}.part", tmp / checkpoint.STATE)  # the folder is complete from here on
        return checkpoint.publish(self.out_dir)

    def load_checkpoint(self) -> bool:
        path = checkpoint.state_path(self.out_dir)
        if not path.exists():
            return False
        state = torch.load(path, weights_only=False)
        if config_differences(state["config"], asdict(self.config)):
            differences = "; ".join(config_differences(state["config"], asdict(self.config)))
            raise ValueError(
                f"{path} was written by a run with another configuration ({differences}); "
                "resume it with the options it was started with"
            )
        self.buffer = ReplayBuffer.load(path.parent / "buffer.npz")
        self.counters = Counters(**state["counters"])
        self.agent.load_state_dict(state["agent"])
        self.ensemble.load_state_dict(state["ensemble"])
        self.labels.load_state(state["labels"])
        self.unlabelled = state.get("unlabelled", np.zeros((0, 2), np.int64))
        self.pending = state["pending"]
        self._answers_outstanding = bool(self.pending)
        self.entropy_stats.load_state_dict(state["entropy_stats"])
        self.rng.bit_generator.state = state["rng"]
        if state["label_source"] is not None:
            self.label_source.load_state_dict(state["label_source"])
        torch.set_rng_state(state["torch_rng"])
        if state.get("cuda_rng") is not None and self.device.type == "cuda":
            torch.cuda.set_rng_state_all(state["cuda_rng"])
        self.env.set_rng_state(state["env_rng"])
        self.eval_rows, self.train_rows = state["eval_rows"], state["train_rows"]
        _write_csv(self.out_dir / "eval.csv", EVAL_FIELDS, self.eval_rows)
        _write_csv(self.out_dir / "train.csv", TRAIN_FIELDS, self.train_rows)
        return True


def train(
    config: TrainConfig,
    out_dir: Path,
    *,
    resume: bool = False,
    progress: bool = True,
    label_source: LabelSource | None = None,
) -> Counters:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(config, out_dir, label_source)
    finished = False
    try:
        if resume and not trainer.load_checkpoint():
            raise FileNotFoundError(f"no checkpoint to resume in {out_dir / 'checkpoint'}")
        if not resume:
            for name in ("train.csv", "eval.csv"):
                (out_dir / name).unlink(missing_ok=True)
        (out_dir / "config.json").write_text(json.dumps(asdict(config), indent=2))
        counters = trainer.run(progress=progress)
        finished = True
        finish = getattr(trainer.label_source, "finish", None)
        if finish is not None:
            finish()
    finally:
        close = getattr(trainer.label_source, "close", None)
        if close is not None:  # a run cut short (stopped, failed) does not wait for its uploads
            close(wait=finished)
    summary = {
        **asdict(counters),
        "method": config.method,
        "final_eval": trainer.eval_rows[-1],
        "pending": len(trainer.pending),
        # which numerics the run had: SAC's bf16 autocast is on only where the CPU has fast bf16
        "machine": {
            "cpu": _cpu_model(),
            "sac_bf16": trainer.agent.bf16,
            "onpolicy_bf16": trainer.log_prob.keywords["bf16"],
            "cpu_flags": _cpu_flags(),
            # the kernels torch dispatched to (AVX2, AVX512, ...; ATEN_CPU_CAPABILITY chooses)
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "torch": torch.__version__,
        },
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return counters


def config_differences(saved: dict, current: dict, prefix: str = "") -> list[str]:
    """What differs between a checkpoint's configuration and this run's, field by field (a field
    newer than the checkpoint, at its default, is no difference)."""
    out = []
    defaults = asdict(TrainConfig()) if not prefix else {}
    for key in sorted(set(saved) | set(current)):
        if key not in saved and not prefix and key in defaults and current.get(key) == defaults[key]:
            continue
        a, b = saved.get(key, "(absent)"), current.get(key, "(absent)")
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a} in the checkpoint, {b} now")
    return out


def checkpoint_differences(out_dir: Path, config: TrainConfig) -> list[str]:
    """How `config` differs from the one the run folder's checkpoint was written with."""
    state = torch.load(checkpoint.state_path(out_dir), map_location="cpu", weights_only=False)
    return config_differences(state["config"], asdict(config))


def _cpu_model() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo), or the platform's word for it."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def _cpu_flags() -> str:
    """The CPU features a seed's numerics depend on (fast bf16 and AMX, AVX-512): a run differs
    between hosts that differ in them."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                return " ".join(sorted(f for f in flags if f.startswith(("avx512", "amx", "avx2", "fma"))))
    except OSError:
        pass
    return ""


def _rollout(env: Env, act, states: list | None = None) -> tuple[float, float, np.ndarray, np.ndarray]:
    """One episode with `act(obs) -> action`: its return, its success (NaN where the task has none),
    its inputs [T, obs+act] and true rewards [T]; `states` collects the simulator states."""
    obs, total, success, done = env.reset(), 0.0, 0.0, False
    inputs, rewards = [], []
    if states is not None:
        states.append(env.sim_state())
    while not done:
        action = act(obs)
        result = env.step(action)
        if states is not None:
            states.append(env.sim_state())
        inputs.append(np.concatenate([obs, action]))
        rewards.append(result.reward)
        total += result.reward
        success = max(success, result.success) if env.has_success else math.nan
        obs, done = result.obs, result.terminated or result.truncated
    return total, success, np.asarray(inputs, np.float32), np.asarray(rewards)


def _write_csv(path: Path, fields: list[str], rows: list[dict], append: bool = False) -> None:
    new = not append or not path.exists()
    with open(path, "a" if append else "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        if new:
            writer.writeheader()
        writer.writerows(rows)


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, disable=not enabled, unit="step", dynamic_ncols=True, mininterval=1.0)
