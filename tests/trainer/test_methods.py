"""SURF, RUNE and MRN (issue 37): each mechanism's pieces, and each composed into a run."""

from __future__ import annotations

import copy
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from trainer import mrn, rune, surf
from trainer.buffer import ReplayBuffer
from trainer.config import preset, with_methods
from trainer.loop import Trainer
from trainer.networks import EnsembleMLP
from trainer.reward_model import RewardConfig, RewardEnsemble
from trainer.sac import SAC, Batch, SACConfig

# SURF


def test_the_pseudo_label_mask_holds_exactly_the_pairs_at_or_above_the_threshold():
    threshold = 0.99
    edge = math.log(threshold / (1 - threshold))  # sigmoid(edge) = threshold
    differences = torch.tensor([edge + 1e-3, edge - 1e-3, -(edge + 1e-3), -(edge - 1e-3), 0.0, 20.0])
    first = torch.zeros_like(differences)
    labels, mask = surf.pseudo_labels(first, differences, threshold)
    assert mask.tolist() == [True, False, True, False, False, True]
    assert labels.tolist() == [1.0, 1.0, 0.0, 0.0, 0.0, 1.0]  # second better where its return is higher
    # the mask is symmetric: a pair and its swap are one question
    _, swapped = surf.pseudo_labels(differences, first, threshold)
    assert swapped.tolist() == mask.tolist()


def test_surf_crops_share_one_length_per_pair_within_the_range_and_start_anywhere_that_fits():
    rng = np.random.default_rng(0)
    masks = surf.surf_crop_masks(20_000, 60, 50, 5, rng)  # SURF's: 50 +- 5 steps of a 60-step padded segment
    assert masks.shape == (2, 20_000, 60)
    lengths = masks.sum(-1)
    assert (lengths[0] == lengths[1]).all()  # one length per pair, both segments
    assert lengths.min() == 45 and lengths.max() == 55
    assert set(np.unique(lengths[0])) == set(range(45, 56))  # every length of the range is drawn
    for j in (0, 1):  # one contiguous run of steps, starting in [0, 60 - L]
        starts = masks[j].argmax(-1)
        assert (np.diff(masks[j].astype(int), axis=-1) == 1).sum(-1).max() <= 1
        assert starts.min() == 0 and (starts + lengths[j]).max() == 60
        assert ((starts + lengths[j]) <= 60).all()
    assert (masks[0].argmax(-1) != masks[1].argmax(-1)).mean() > 0.8  # the starts are each segment's own


def test_a_surf_fit_takes_its_rule_s_steps_and_learns_from_labels_and_confident_pseudo_labels():
    rng = np.random.default_rng(1)
    dim, padded = 4, 14  # segment 10 with a window of 2 on each side
    ensemble = RewardEnsemble(dim, RewardConfig(hidden_dim=32, segment_length=10, batch_size=16), torch.device("cpu"))

    def pairs(n):
        return rng.normal(size=(n, padded, dim)).astype(np.float32), rng.normal(size=(n, padded, dim)).astype(
            np.float32
        )

    first, second = pairs(40)
    true = lambda x: x[:, 2:-2, 0].sum(-1)  # noqa: E731  (the judged part's feature 0)
    targets = (true(second) > true(first)).astype(np.float64)
    targets[0] = np.nan  # a skip is not trained on
    u_first, u_second = pairs(200)
    seen = []

    def unlabelled(index):
        seen.append(index.shape)
        return u_first[index], u_second[index]

    result = surf.fit_surf(
        ensemble,
        first,
        second,
        targets,
        unlabelled,
        200,
        segment_length=10,
        window=2,
        threshold=0.9,
        mu=2,
        lambda_u=1.0,
        crop_range=2,
        update_multiplier=30,
        rng=rng,
    )
    assert result.num_pairs == 39 and result.epochs == math.ceil(30 * 39 / 16)  # ceil(multiplier x labels / batch)
    assert seen and all(shape == (3, 32) or shape[1] < 32 for shape in seen)  # mu x the labelled batch, per member
    test_first, test_second = pairs(300)
    probabilities = ensemble.preference_probabilities(test_first[:, 2:-2], test_second[:, 2:-2]).mean(0)
    assert ((probabilities > 0.5) == (true(test_second) > true(test_first))).mean() > 0.7  # chance: 0.5


def test_a_surf_run_pads_its_queries_and_adds_unlabelled_pairs_per_query_asked(tmp_path):
    config = replace(preset("tiny", "walker_walk", "surf"), budget=20, steps=1400)
    trainer = Trainer(config, tmp_path)
    trainer.run(progress=False)
    length, window = config.reward.segment_length, config.surf.window
    assert config.selection_scheme == "disagreement" and config.method == "surf"
    assert trainer.labels.first.shape[1] == length + 2 * window  # stored padded
    assert len(trainer.unlabelled) == trainer.counters.queries * config.surf.unlabelled_ratio
    # the unlabelled pairs are padded segments of whole stored episodes
    starts, lengths = trainer.buffer.stored_episodes()
    for start in trainer.unlabelled.ravel():
        episode = np.searchsorted(starts, start, side="right") - 1
        assert start + length + 2 * window <= starts[episode] + lengths[episode]
    # the teacher judged the central part: the inputs kept are its steps with the window on each side
    first_inputs = trainer.labels.first[0]
    matches = [
        t
        for t in range(trainer.buffer.total - len(first_inputs) + 1)
        if np.array_equal(trainer.buffer.segment_inputs(np.array([t]), len(first_inputs))[0], first_inputs)
    ]
    assert matches, "a labelled segment is a stretch of the buffer"


# RUNE


def test_runes_weight_decays_exponentially_in_the_global_step():
    weights = np.array([rune.bonus_weight(t, 0.05, 1e-3) for t in (0, 1, 10, 1000, 2000)])
    assert weights[0] == 0.05 and weights[1] == pytest.approx(0.05 * 0.999)
    assert weights[3] / weights[0] == pytest.approx(weights[4] / weights[3])  # a constant ratio per 1000 steps
    assert (np.diff(weights) < 0).all()
    assert rune.bonus_weight(123, 0.05, 0.0) == 0.05


def test_the_buffer_s_bonus_is_the_weight_times_the_members_std():
    buffer = ReplayBuffer(10, 2, 1, 1, reward_members=3)
    members = np.array([[0.0, 1.0, 2.0], [1.0, 1.0, 1.0]] * 5, np.float32)
    for _row in range(10):
        buffer.add(np.zeros(2), np.zeros(1), 0.0, 0.0, np.zeros(2), False, np.zeros(1))
    with pytest.raises(ValueError, match="current reward"):  # rows added before any relabel have none
        buffer.sample(8, np.random.default_rng(0), torch.device("cpu"), spread_weight=0.5)
    buffer.relabel(lambda inputs: members[: len(inputs)])
    batch = buffer.sample(64, np.random.default_rng(0), torch.device("cpu"), spread_weight=0.5)
    spread = np.sqrt(2 / 3)  # numpy's std of 0, 1, 2 (ddof 0)
    assert {round(float(v), 5) for v in batch.critic_bonus.squeeze(-1)} == {round(0.5 * spread, 5), 0.0}
    assert buffer.sample(8, np.random.default_rng(0), torch.device("cpu")).critic_bonus is None


def _batch(rng, obs_dim=3, action_dim=2, size=32, bonus=None):
    as_t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return Batch(
        as_t(rng.normal(size=(size, obs_dim))),
        as_t(rng.uniform(-1, 1, (size, action_dim))),
        as_t(rng.normal(size=(size, 1))),
        as_t(rng.normal(size=(size, obs_dim))),
        torch.ones(size, 1),
        None if bonus is None else as_t(bonus),
    )


def _agents(critic_lr=1e-3):
    torch.manual_seed(0)
    agent = SAC(3, 2, SACConfig(hidden_dim=16, batch_size=32, critic_lr=critic_lr), torch.device("cpu"))
    return agent, copy.deepcopy(agent)


def _same(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters()))


def test_runes_bonus_enters_the_critics_target_and_nothing_else():
    rng = np.random.default_rng(0)
    batch = _batch(rng)
    bonus = rng.uniform(0, 1, (32, 1))
    with_bonus, shifted = _agents()
    # a bonus is a reward added in the critic's target: the same as rewards + bonus with no bonus
    torch.manual_seed(1)
    with_bonus.update(batch._replace(critic_bonus=torch.as_tensor(bonus, dtype=torch.float32)))
    torch.manual_seed(1)
    shifted.update(batch._replace(rewards=batch.rewards + torch.as_tensor(bonus, dtype=torch.float32)))
    assert _same(with_bonus.critic, shifted.critic) and _same(with_bonus.actor, shifted.actor)
    # it changes the critic ...
    plain, bonused = _agents()
    for agent, b in ((plain, None), (bonused, bonus)):
        torch.manual_seed(1)
        agent.update(batch._replace(critic_bonus=None if b is None else torch.as_tensor(b, dtype=torch.float32)))
    assert not _same(plain.critic, bonused.critic)
    # ... and never the actor's loss: with a critic that does not move, the actor's step is the same
    plain, bonused = _agents(critic_lr=0.0)
    for agent, b in ((plain, None), (bonused, bonus)):
        torch.manual_seed(1)
        agent.update(batch._replace(critic_bonus=None if b is None else torch.as_tensor(b, dtype=torch.float32)))
    assert _same(plain.critic, bonused.critic) and _same(plain.actor, bonused.actor)


def test_a_rune_run_adds_the_decayed_bonus_after_its_first_session_only(tmp_path):
    config = replace(preset("tiny", "walker_walk", "rune"), steps=1300)
    trainer = Trainer(config, tmp_path)
    assert trainer._sac_batch().critic_bonus is None if trainer.buffer.size else True
    trainer.run(progress=False)
    assert trainer.counters.sessions >= 1
    batch = trainer._sac_batch()
    weight = rune.bonus_weight(trainer.counters.step, config.rune.beta_init, config.rune.beta_decay)
    assert batch.critic_bonus is not None and float(batch.critic_bonus.max()) > 0
    assert float(batch.critic_bonus.max()) <= weight * 1.0 + 1e-6  # members' rewards lie in [-1, 1]: std <= 1


# MRN


def _tiny_critic():
    torch.manual_seed(0)
    return EnsembleMLP(2, 5, 1, 8, 2).double()


def test_mrns_hypergradient_through_the_unrolled_step_matches_finite_differences():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    critic = _tiny_critic()
    reward_net = EnsembleMLP(1, 5, 1, 6, 1, output_activation=torch.nn.Tanh()).double()
    as_t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    batch = Batch(
        as_t(rng.normal(size=(16, 3))),
        as_t(rng.uniform(-1, 1, (16, 2))),
        None,
        as_t(rng.normal(size=(16, 3))),
        torch.ones(16, 1, dtype=torch.float64),
    )
    target_v = as_t(rng.normal(size=(16, 1)))
    first, second = as_t(rng.normal(size=(6, 5))), as_t(rng.normal(size=(6, 5)))
    targets = as_t([1.0, 0.0, 1.0, 0.5, 0.0, 1.0])

    def loss_of_reward():
        rewards = reward_net(torch.cat([batch.obs, batch.actions], -1))[0]
        params = mrn.unrolled_critic(critic, rewards, batch, target_v, 0.99, lr=0.5)
        return mrn.outer_loss(critic, params, first, second, targets)

    loss = loss_of_reward()
    grads = torch.autograd.grad(loss, list(reward_net.parameters()))
    assert sum(float(g.abs().sum()) for g in grads) > 1e-6  # the second-order path carries a gradient
    eps = 1e-6
    for param, grad in zip(reward_net.parameters(), grads):
        flat, numeric = param.data.view(-1), torch.zeros_like(param).view(-1)
        for i in range(flat.numel()):
            keep = flat[i].item()
            flat[i] = keep + eps
            up = float(loss_of_reward())
            flat[i] = keep - eps
            down = float(loss_of_reward())
            flat[i] = keep
            numeric[i] = (up - down) / (2 * eps)
        assert torch.allclose(grad.view(-1), numeric, rtol=1e-4, atol=1e-7)


def test_the_unrolled_step_is_one_sgd_step_of_the_critics_loss():
    critic = _tiny_critic()
    rng = np.random.default_rng(1)
    as_t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    batch = Batch(
        as_t(rng.normal(size=(8, 3))),
        as_t(rng.normal(size=(8, 2))),
        None,
        as_t(rng.normal(size=(8, 3))),
        torch.ones(8, 1, dtype=torch.float64),
    )
    rewards, target_v = as_t(rng.normal(size=(8, 1))), as_t(rng.normal(size=(8, 1)))
    params = mrn.unrolled_critic(critic, rewards, batch, target_v, 0.9, lr=0.1)
    q = critic(torch.cat([batch.obs, batch.actions], -1))
    loss = F.mse_loss(q, (rewards + 0.9 * target_v).unsqueeze(0).expand_as(q)) * 2
    grads = torch.autograd.grad(loss, list(critic.parameters()))
    for (name, p), g in zip(critic.named_parameters(), grads):
        assert torch.allclose(params[name], p - 0.1 * g)


def test_the_bilevel_update_moves_the_reward_and_leaves_the_agent_alone():
    rng = np.random.default_rng(2)
    agent, before = _agents()
    ensemble = RewardEnsemble(5, RewardConfig(hidden_dim=16), torch.device("cpu"))
    reward_before = copy.deepcopy(ensemble.net)
    first, second = (torch.as_tensor(rng.normal(size=(10, 5)), dtype=torch.float32) for _ in range(2))
    targets = torch.as_tensor(rng.integers(0, 2, 10), dtype=torch.float32)
    loss = mrn.bilevel_update(agent, ensemble, _batch(rng), first, second, targets, outer_weight=0.1)
    assert loss > 0 and not _same(ensemble.net, reward_before)
    assert _same(agent.critic, before.critic) and _same(agent.actor, before.actor)
    assert _same(agent.critic_target, before.critic_target)


def test_an_mrn_run_takes_its_bilevel_steps_only_while_the_budget_lasts(tmp_path):
    config = replace(
        preset("tiny", "walker_walk", "mrn"),
        steps=2000,
        mrn=replace(preset("tiny", "walker_walk").mrn, enabled=True, every_steps=50),
    )
    trainer = Trainer(config, tmp_path)
    steps_with_budget = []
    original = trainer._mrn_step

    def counting(batch):
        steps_with_budget.append((trainer.counters.step, trainer.counters.queries))
        return original(batch)

    trainer._mrn_step = counting
    trainer.run(progress=False)
    assert trainer.counters.queries == config.budget  # spent before the end
    assert steps_with_budget and all(q < config.budget for _, q in steps_with_budget)
    assert all(step % 50 == 0 for step, _ in steps_with_budget)
    assert trainer.counters.mrn_updates == len(steps_with_budget) and trainer.counters.mrn_s > 0
    # between the first session and the budget's end, every 50th step had one
    first_session = min(step for step, _ in steps_with_budget)
    last = max(step for step, _ in steps_with_budget)
    assert len(steps_with_budget) == (last - first_session) // 50 + 1


# composition and options


def test_methods_compose_with_any_scheme_and_name_themselves():
    config = with_methods(preset("cpu", "walker_walk", "duo"), surf=True, rune=True).validate()
    assert config.method == "duo+surf+rune" and config.selection_scheme == "duo"
    assert config.query_length == config.reward.segment_length + 2 * config.surf.window
    assert preset("cpu", "walker_walk", "mrn").method == "mrn"
    with pytest.raises(ValueError, match="scheme sac"):
        with_methods(preset("cpu", "walker_walk", "sac"), rune=True).validate()
    # QPA's one network has no spread: composed with RUNE it takes RUNE's three members
    assert with_methods(preset("cpu", "walker_walk", "qpa"), rune=True).validate().reward.ensemble_size == 3
    assert preset("cpu", "walker_walk", "qpa").reward.ensemble_size == 1
    with pytest.raises(ValueError, match="2 members"):  # a config built by hand gets a clear error
        replace(
            preset("cpu", "walker_walk", "qpa"), rune=replace(preset("cpu", "walker_walk").rune, enabled=True)
        ).validate()
