import glob
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn as nn

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import macd_mamujoco  # noqa: E402
from envs.mamujoco import MaMuJoCo  # noqa: E402
from macd_mamujoco import (  # noqa: E402
    CREDIT_PANEL, Args, Learner, Replay, TwoHot, categorical_kl, coalition_actions, coma_actions, coma_alternatives,
    credit_panel,
    counterfactual_q, credit_advantage, imagine, kl_losses, lambda_return, macd_coalitions, ppo_actor_loss,
    shapley_coalitions, symexp, symlog, write_state_error,
)
from plot import lazy_agents, read_run  # noqa: E402
from test_progress import sigterm_when_shown  # noqa: E402

TINY = dict(hidden_dim=32, deter_dim=32, stoch_groups=4, stoch_classes=4, heads=2, ff_dim=64, twohot_bins=41)
TINY_FLAGS = ["--total-timesteps", "240", "--eval-interval", "120", "--eval-episodes", "1", "--max-episode-steps", "80", "--learning-starts", "80", "--model-epochs", "2",
              "--model-batch-size", "4", "--seq-len", "8", "--imag-epochs", "1", "--imag-batch-size", "2",
              "--imag-horizon", "4", "--ppo-epochs", "2", "--ppo-minibatch-size", "16", "--hidden-dim", "32",
              "--deter-dim", "32", "--stoch-groups", "4", "--stoch-classes", "4", "--heads", "2", "--ff-dim", "64"]


# --- math helpers --------------------------------------------------------------------------------------------
def test_symlog_symexp_are_inverse():
    x = torch.tensor([-1e4, -3.0, -0.5, 0.0, 0.5, 3.0, 1e4], dtype=torch.float64)
    assert torch.allclose(symexp(symlog(x)), x)
    assert symlog(torch.tensor(math.e - 1)).item() == pytest.approx(1.0)


def test_twohot_matches_eq7_by_hand():
    th = TwoHot(5, 2.0)  # bins -2, -1, 0, 1, 2 in symlog space
    y = torch.tensor(math.expm1(0.25))  # symlog(y) = 0.25, between b_2 = 0 and b_3 = 1
    assert torch.allclose(th.encode(y), torch.tensor([0.0, 0.0, 0.75, 0.25, 0.0]))
    y = torch.tensor(-math.expm1(1.5))  # symlog(y) = -1.5, between b_0 = -2 and b_1 = -1
    assert torch.allclose(th.encode(y), torch.tensor([0.5, 0.5, 0.0, 0.0, 0.0]))


def test_twohot_round_trip_and_expected_value_decode():
    th = TwoHot(255, 20.0)
    y = torch.tensor([-500.0, -2.5, 0.0, 0.3, 7.0, 1234.0])
    target = th.encode(y)
    assert torch.allclose(target.sum(-1), torch.ones(6))
    assert ((target > 0).sum(-1) <= 2).all()
    assert torch.allclose(th.decode(target.log()), y, rtol=1e-4, atol=1e-4)  # softmax(log p) = p
    # expected-value decode: symexp of the probability-weighted bins, by hand for two bins of weight 1/2
    logits = torch.full((255,), -1e9)
    logits[[127, 128]] = 0.0
    assert th.decode(logits).item() == pytest.approx(math.expm1(20.0 / 254), rel=1e-5)


def test_kl_and_free_bits_with_stop_gradients():
    p = torch.tensor([[[0.5, 0.5]]]).log()
    q = torch.tensor([[[0.9, 0.1]]]).log()
    by_hand = 0.5 * math.log(0.5 / 0.9) + 0.5 * math.log(0.5 / 0.1)
    assert categorical_kl(p.exp(), p, q).item() == pytest.approx(by_hand, rel=1e-6)
    assert categorical_kl(p.exp(), p, p).item() == pytest.approx(0.0, abs=1e-7)
    post, prior = p.clone().requires_grad_(), q.clone().requires_grad_()
    dyn, rep = kl_losses(post, prior, free_nats=0.1)
    assert dyn.item() == pytest.approx(by_hand) and rep.item() == pytest.approx(by_hand)
    dyn.sum().backward()
    assert post.grad is None and prior.grad.abs().sum() > 0  # L_dyn trains the prior only
    post, prior = p.clone().requires_grad_(), q.clone().requires_grad_()
    kl_losses(post, prior, free_nats=0.1)[1].sum().backward()
    assert prior.grad is None and post.grad.abs().sum() > 0  # L_rep trains the posterior only
    dyn, rep = kl_losses(p, q, free_nats=1.0)  # KL = 0.51 nats < 1 free nat
    assert dyn.item() == 1.0 and rep.item() == 1.0
    # two agents (..., N, groups, classes), KLs 0.51 and 0: floored per agent 1 + 1, on the joint latent max(1, 0.51)
    post, prior = torch.stack([p, p], -3), torch.stack([q, p], -3)
    assert kl_losses(post, prior, free_nats=1.0)[0].item() == pytest.approx(2.0)
    assert kl_losses(post, prior, free_nats=1.0, scope="joint")[0].item() == pytest.approx(1.0)
    assert kl_losses(post, prior, free_nats=0.3, scope="joint")[1].item() == pytest.approx(by_hand)
    assert kl_losses(post, prior, free_nats=0.3)[1].item() == pytest.approx(by_hand + 0.3)
    # one softmax and two log-softmaxes serve both KLs: the values and gradients of two KLs computed apart
    def kl(p_logits, q_logits):
        return (p_logits.softmax(-1) * (p_logits.log_softmax(-1) - q_logits.log_softmax(-1))).sum((-2, -1))

    def apart(post, prior, free_nats):
        return kl(post.detach(), prior).sum(-1), kl(post, prior.detach()).sum(-1)
    logits = torch.randn(2, 3, 2, 4, 5, generator=torch.Generator().manual_seed(0))
    grads = []
    for losses in (kl_losses, apart):
        post, prior = (x.clone().requires_grad_() for x in logits)
        dyn, rep = losses(post, prior, -1.0)  # no floor
        (0.5 * dyn.sum() + 0.1 * rep.sum()).backward()
        grads.append((dyn, rep, post.grad, prior.grad))
    assert all(torch.allclose(a, b, rtol=1e-6, atol=1e-7) for a, b in zip(*grads))


def test_lambda_return_by_hand():
    r = torch.tensor([1.0, 2.0, 3.0])
    disc = torch.tensor([0.9, 0.45, 0.9])  # gamma = 0.9 and a continuation of 0.5 at step 2
    v = torch.tensor([10.0, 20.0, 30.0])  # V(x_1), V(x_2), V(x_3)
    g1 = lambda_return(r, disc, v, 1.0)  # Eq. 8: sum of discounted rewards to the horizon, then V(x_H)
    assert g1[0].item() == pytest.approx(1 + 0.9 * 2 + 0.9 * 0.45 * 3 + 0.9 * 0.45 * 0.9 * 30)
    assert g1[2].item() == pytest.approx(3 + 0.9 * 30)
    g0 = lambda_return(r, disc, v, 0.0)  # one-step TD targets
    assert torch.allclose(g0, torch.tensor([1 + 0.9 * 10, 2 + 0.45 * 20, 3 + 0.9 * 30]))


# --- shapes through the model ----------------------------------------------------------------------------------
def fill_replay(env, steps, seed=0):
    rng = np.random.default_rng(seed)
    rep = Replay(steps + 100, env.n_agents, env.obs_dim, env.act_dim, env.state_dim)
    zero = np.zeros((env.n_agents, env.act_dim), np.float32)
    obs, state = env.reset(seed=seed)
    rep.add(obs=obs, state=state, prev_act=zero, reward=0.0, cont=1.0, first=1.0)
    for _ in range(steps):
        a = (rng.uniform(env.act_low, env.act_high) * env.act_mask).astype(np.float32)
        obs, state, r, term, trunc = env.step(a)
        rep.add(obs=obs, state=state, prev_act=a, reward=r, cont=float(not term), first=0.0)
        if term or trunc:
            obs, state = env.reset()
            rep.add(obs=obs, state=state, prev_act=zero, reward=0.0, cont=1.0, first=1.0)
    return rep


@pytest.mark.parametrize("scenario,conf,obsk,obs_dims,act_dims", [
    ("HalfCheetah", "2x3", 0, [11, 11], [3, 3]),
    ("Hopper", "3x1", 1, [8, 9, 8], [1, 1, 1]),  # unequal observations
    ("Humanoid", "9|8", 0, [236, 167], [9, 8]),  # unequal actions
])
def test_shapes_through_world_model(scenario, conf, obsk, obs_dims, act_dims):
    env = MaMuJoCo(scenario, conf, obsk, max_episode_steps=20)
    assert env.obs_mask.sum(1).tolist() == obs_dims and env.act_mask.sum(1).tolist() == act_dims
    torch.manual_seed(0)
    args = Args(**TINY)
    learner = Learner(args, env, torch.device("cpu"))
    N, T, B = env.n_agents, 6, 3
    batch = fill_replay(env, 30).sample(np.random.default_rng(0), B, T, "cpu")
    assert batch["obs"].shape == (T, B, N, max(obs_dims)) and batch["prev_act"].shape == (T, B, N, max(act_dims))
    total, losses = learner.wm.loss(batch, args)
    assert total.ndim == 0 and torch.isfinite(total)
    h, z, prior, post = learner.wm.observe(batch["obs"], batch["prev_act"], batch["first"])
    assert h.shape == (T, B, N, 32) and z.shape == (T, B, N, 16) and post.shape == (T, B, N, 4, 4)
    traj = imagine(learner.wm, learner.actor, h[-1], z[-1], horizon=4)
    assert traj["h"].shape == (5, B, N, 32) and traj["a"].shape == (4, B, N, max(act_dims))
    assert traj["reward"].shape == (4, B) and traj["logp"].shape == (4, B, N)
    pad = torch.as_tensor(env.act_mask) == 0  # padded action entries stay zero, inside the bounds otherwise
    assert (traj["a"][..., pad] == 0).all()
    assert (traj["a"].abs() <= torch.as_tensor(env.act_high) + 1e-6).all()
    q, adv = macd_q(learner.wm, learner.actor, learner.critic, traj["h"][0], traj["z"][0], traj["a"][0], 3, 0.99)
    assert q.shape == (B, N + 1) and adv.shape == (B, N)


def test_padded_action_entries_do_not_enter_log_prob():
    env = MaMuJoCo("Humanoid", "9|8", 0, max_episode_steps=5)
    learner = Learner(Args(**TINY), env, torch.device("cpu"))
    x = torch.randn(4, 2, learner.wm.x_dim)
    u = torch.randn(4, 2, 9)
    logp, ent = learner.actor.log_prob_entropy(x, u)
    u2 = u.clone()
    u2[:, 1, 8] = 100.0  # agent 1 has 8 actions: entry 8 is padding
    logp2, _ = learner.actor.log_prob_entropy(x, u2)
    assert torch.equal(logp, logp2)
    u2[:, 0, 8] = 100.0  # a real entry of agent 0
    assert not torch.equal(learner.actor.log_prob_entropy(x, u2)[0][:, 0], logp[:, 0])


# --- Eq. 9 on hand-built models --------------------------------------------------------------------------------
def macd_q(wm, actor, critic, h, z, a, hc, gamma, default=0.0):
    """Eq. 9's branch values Q (B, N+1) and advantages (B, N)."""
    masks, plus, minus, weight = macd_coalitions(a.shape[1])
    q = counterfactual_q(wm, actor, critic, h, z, coalition_actions(a, masks, default), hc, gamma)
    return q, credit_advantage(q, plus, minus, weight)


class HandWorld:
    """h_{i,t} holds agent i's last action; the reward after each transition is 2 * (agent 0's action) + 1; the
    continuation is `cont`. Agent 1's action changes nothing."""
    groups, classes = 1, 2

    def __init__(self, cont=1.0):
        self.cont = cont

    def img_step(self, h, z, a, uniform=None):
        return a[..., :1].clone(), z

    def reward_cont(self, h, z):
        return 2 * h[..., 0, 0] + 1, torch.full_like(h[..., 0, 0], self.cont)


class HandActor:
    """Every agent always takes 0.5."""

    def sample(self, x, noise=None):
        a = torch.full((*x.shape[:-1], 1), 0.5)
        return a, a, torch.zeros(x.shape[:-1])


class HandCritic:
    def __init__(self, fn):
        self.fn = fn

    def value(self, h, z):
        return self.fn(h)


@pytest.mark.parametrize("cont", [1.0, 0.8])
@pytest.mark.parametrize("hc", [1, 3, 8])
def test_counterfactual_advantage_on_hand_built_model(hc, cont):
    gamma, a0 = 0.9, torch.tensor([0.3, -0.7])
    a = torch.stack([a0, torch.tensor([0.9, 0.1])], 1)[..., None]  # (B=2, N=2, A=1): agents 0 and 1
    h, z = torch.zeros(2, 2, 1), torch.zeros(2, 2, 1)
    q, adv = macd_q(HandWorld(cont), HandActor(), HandCritic(lambda h: torch.full_like(h[..., 0, 0], 10.0)), h, z, a,
                    hc, gamma)
    # factual branch by hand: r_1 = 2 a0 + 1, then r = 2 * 0.5 + 1 = 2 from the policy, then gamma^Hc c^Hc V = 10
    d = gamma * cont
    by_hand = (2 * a0 + 1) + sum(d ** k * 2 for k in range(1, hc)) + d ** hc * 10
    assert torch.allclose(q[:, 0], by_hand)
    assert torch.allclose(adv[:, 0], 2 * a0)  # Q(a) - Q({d, a_-0}): only r_1 differs, by 2 (a0 - 0)
    assert torch.equal(adv[:, 1], torch.zeros(2))  # agent 1 changes nothing: exactly zero


def test_counterfactual_horizon_zero_is_critic_only():
    a = torch.tensor([[[0.4], [0.9]]])
    h = z = torch.zeros(1, 2, 1)
    q, adv = macd_q(HandWorld(), HandActor(), HandCritic(lambda h: 3 * h[..., 0, 0]), h, z, a, 0, 0.9)
    # no reward term: Q = V(x'_1), and V reads agent 0's first action only
    assert torch.allclose(q, torch.tensor([[1.2, 0.0, 1.2]]))
    assert torch.equal(adv, torch.tensor([[1.2, 0.0]]))


def test_macd_branches_replace_one_agent_by_default():
    a = torch.arange(6.0).view(1, 3, 2) + 1
    b = coalition_actions(a, macd_coalitions(3)[0], 0.0)
    assert b.shape == (1, 4, 3, 2) and torch.equal(b[0, 0], a[0])
    for i in range(3):
        expected = a[0].clone()
        expected[i] = 0
        assert torch.equal(b[0, i + 1], expected)


# --- every credit rule on hand-built models with known answers ----------------------------------------------------
class ActionWorld:
    """The state after a transition is the joint action itself (h = a, (..., N, 1)), the reward is reward_fn of it;
    with H_c = 1 and V = 0, Q(branch) = reward_fn(first joint action)."""
    groups, classes = 1, 2

    def __init__(self, reward_fn):
        self.reward_fn = reward_fn

    def img_step(self, h, z, a, uniform=None):
        return a.clone(), z

    def reward_cont(self, h, z):
        return self.reward_fn(h[..., 0]), torch.ones(h.shape[:-2])


class GaussianActor:
    """pi_i = N(0.2, 0.5^2) for every agent."""

    def sample(self, x, noise=None):
        noise = torch.randn(*x.shape[:-1], 1) if noise is None else noise
        return 0.2 + 0.5 * noise, noise, torch.zeros(x.shape[:-1])


def rule_advantage(rule, reward_fn, a, samples=8, shapley_exact_max=6):
    """The advantages (B, N) of `rule` with the first actions a (B, N, 1), d = 0, H_c = 1, V = 0."""
    wm, actor, critic = ActionWorld(reward_fn), GaussianActor(), HandCritic(lambda h: torch.zeros(h.shape[:-2]))
    B, N = a.shape[:2]
    h = z = torch.zeros(B, N, 1)
    if rule == "coma":
        alternatives, weight = coma_alternatives(actor, torch.zeros(B, N, 1), samples)
        first, plus, minus = coma_actions(a, alternatives)
    else:
        masks, plus, minus, weight = (macd_coalitions(N) if rule == "macd"
                                      else shapley_coalitions(N, shapley_exact_max, samples))
        first = coalition_actions(a, masks, 0.0)
    return credit_advantage(counterfactual_q(wm, actor, critic, h, z, first, 1, 0.9), plus, minus, weight)


A3 = torch.tensor([[[0.7], [-0.4], [1.3]], [[-1.1], [0.5], [0.9]]])  # (B=2, N=3, 1)
TERMS = [lambda x: 3 * x, lambda x: x ** 2 + 1, lambda x: torch.sin(x)]  # f_i, with f_1(d) = f_1(0) = 1


def additive(x):
    return sum(f(x[..., i]) for i, f in enumerate(TERMS))


@pytest.mark.parametrize("rule", ["macd", "shapley"])
def test_additive_reward_macd_and_shapley_give_own_term_minus_default(rule):
    expected = torch.stack([f(A3[:, i, 0]) - f(torch.tensor(0.0)) for i, f in enumerate(TERMS)], 1)
    assert torch.allclose(rule_advantage(rule, additive, A3), expected, atol=1e-5)


def test_additive_reward_coma_gives_own_term_minus_its_expectation():
    # E f_i under N(0.2, 0.25): 3 * 0.2; 0.2^2 + 0.25 + 1; sin: exp(-0.25 / 2) sin(0.2)
    expectation = torch.tensor([0.6, 1.29, math.exp(-0.125) * math.sin(0.2)])
    expected = torch.stack([f(A3[:, i, 0]) for i, f in enumerate(TERMS)], 1) - expectation
    torch.manual_seed(0)
    assert torch.allclose(rule_advantage("coma", additive, A3, samples=20000), expected, atol=0.03)


def both_act(x):  # the "AND" reward: 1 if agents 0 and 1 both act (a != d = 0); agent 2 changes nothing
    return ((x[..., 0] != 0) & (x[..., 1] != 0)).float()


@pytest.mark.parametrize("rule,expected", [("macd", [1.0, 1.0, 0.0]), ("shapley", [0.5, 0.5, 0.0])])
def test_and_reward(rule, expected):
    assert torch.allclose(rule_advantage(rule, both_act, A3), torch.tensor([expected, expected]))


@pytest.mark.parametrize("rule", ["macd", "coma", "shapley"])
def test_agent_without_effect_gets_exactly_zero(rule):
    def reward(x):  # agent 2 changes nothing
        return torch.exp(x[..., 0]) * x[..., 1] + 0.3 * x[..., 1] ** 3

    torch.manual_seed(0)
    adv = rule_advantage(rule, reward, A3, samples=7, shapley_exact_max=6 if rule != "shapley" else 2)
    assert torch.equal(adv[:, 2], torch.zeros(2)) and (adv[:, :2] != 0).all()


def test_shapley_exact_weights_and_monte_carlo_convergence():
    masks, plus, minus, weight = shapley_coalitions(3, 6, 0)
    assert len(masks) == 8  # all coalitions; agent 0: {} 1/3, {1} 1/6, {2} 1/6, {1, 2} 1/3
    pairs = {tuple(masks[m].nonzero().flatten().tolist()): w.item() for m, w in zip(minus[0], weight[0])}
    assert pairs == pytest.approx({(): 1 / 3, (1,): 1 / 6, (2,): 1 / 6, (1, 2): 1 / 3})
    a = torch.tensor([[[0.8], [-0.6], [1.2], [0.4]]])

    def reward(x):  # N = 4 with interactions
        return x[..., 0] * x[..., 1] + torch.relu(x[..., 2] + x[..., 3]) * x[..., 0] + x[..., 1] * x[..., 2] * x[..., 3] + x[..., 3]

    exact = rule_advantage("shapley", reward, a, shapley_exact_max=4)
    # efficiency: the Shapley values add up to Q(everybody acts) - Q(nobody acts)
    assert exact.sum().item() == pytest.approx((reward(a[..., 0]) - reward(torch.zeros(1, 4))).item(), abs=1e-5)
    torch.manual_seed(0)
    few = rule_advantage("shapley", reward, a, samples=20, shapley_exact_max=3)
    many = rule_advantage("shapley", reward, a, samples=20000, shapley_exact_max=3)
    assert not torch.allclose(few, exact, atol=1e-3)  # an estimate ...
    assert torch.allclose(many, exact, atol=0.01)  # ... that converges to Eq. 4


@pytest.mark.parametrize("credit", ["macd", "rmco", "coma", "shapley"])
def test_every_rule_on_a_real_model_without_action_effects_is_zero(credit):
    """A real (random) world model whose communication block ignores actions: every rule but RMCO (which does not
    look at actions) gives 0 up to float rounding, though the rollouts are random (shared random numbers), and
    RMCO gives every agent the same G_t - V(x_t). Chunks of 20 rollouts split the start states unevenly."""
    env = MaMuJoCo("HalfCheetah", "2x3", 0, max_episode_steps=5)
    torch.manual_seed(0)
    args = Args(**TINY, credit=credit, cf_horizon=3, coma_samples=3, cf_batch_size=20)
    learner = Learner(args, env, torch.device("cpu"))
    S = args.stoch_groups * args.stoch_classes
    with torch.no_grad():
        learner.wm.comm.embed[0].weight[:, S:S + env.act_dim] = 0
        for head in (learner.wm.reward_head, learner.slow_critic.head):  # not the zero init: Q of order 1
            nn.init.normal_(head[-1].weight, std=0.3)
    d = dict(h=torch.randn(16, 2, args.deter_dim), z=learner.wm.sample(learner.wm.probs(torch.randn(16, 2, S))),
             a=torch.rand(16, 2, 3) * 2 - 1, target=torch.randn(16))
    adv, rollouts = learner.advantages(d)
    assert adv.shape == (16, 2) and rollouts == 16 * {"macd": 3, "rmco": 0, "coma": 7, "shapley": 4}[credit]
    if credit == "rmco":
        assert torch.equal(adv[:, 0], adv[:, 1]) and (adv != 0).all()
    else:
        again = learner.advantages(d)[0]
        assert adv.abs().max() < 1e-5 and again.abs().max() < 1e-5
        first = coalition_actions(d["a"], macd_coalitions(2)[0], 0.0)
        q1, q2 = (counterfactual_q(learner.wm, learner.actor, learner.slow_critic, d["h"], d["z"], first, 3, 0.99)
                  for _ in range(2))
        assert (q1 - q2).abs().max() > 0.1  # the rollouts themselves are random


# --- Eq. 12 ----------------------------------------------------------------------------------------------------
def test_ppo_loss_one_ratio_per_agent_and_clipping():
    logp_old = torch.zeros(1, 3)
    logp_new = torch.log(torch.tensor([[1.5, 0.5, 1.1]])).requires_grad_()
    adv = torch.tensor([[1.0, -2.0, 1.0]])
    loss, ratio = ppo_actor_loss(logp_new, logp_old, adv, clip_coef=0.2)
    assert torch.allclose(ratio, torch.tensor([[1.5, 0.5, 1.1]]))
    # agent 0: min(1.5, 1.2) * 1 = 1.2; agent 1: min(0.5 * -2, 0.8 * -2) = -1.6; agent 2: 1.1 * 1 unclipped
    assert loss.item() == pytest.approx(-(1.2 - 1.6 + 1.1))
    loss.backward()
    # clipped agents get no gradient; the unclipped one gets -A * rho = -1.1 (d rho / d logp = rho)
    assert torch.allclose(logp_new.grad, torch.tensor([[0.0, 0.0, -1.1]]))
    # the product of ratios (vanilla MAPPO) would give 1.5 * 0.5 * 1.1 = 0.825 for everyone: not what Eq. 12 does
    assert not torch.allclose(ratio, torch.full((1, 3), 0.825))


# --- learning: the world model learns the team reward of real HalfCheetah data --------------------------------
def test_world_model_learns_reward_of_real_halfcheetah_data():
    env = MaMuJoCo("HalfCheetah", "2x3", 0, max_episode_steps=100)
    torch.manual_seed(0)
    train, test = fill_replay(env, 3000, seed=0), fill_replay(env, 1000, seed=1)
    args = Args(hidden_dim=64, deter_dim=64, stoch_groups=8, stoch_classes=8, heads=2, ff_dim=128, comm_layers=1,
                model_lr=1e-3, model_batch_size=16, seq_len=16, model_epochs=400)
    learner = Learner(args, env, torch.device("cpu"))
    rng = np.random.default_rng(0)

    def reward_mse():
        batch = test.sample(np.random.default_rng(1), 64, 16, "cpu")
        with torch.no_grad():
            h, z = learner.wm.observe(batch["obs"], batch["prev_act"], batch["first"])[:2]
            pred = learner.wm.reward_cont(h, z)[0]
        real = batch["reward"][1:]  # the first step of a sequence has no history to predict from
        return (pred[1:] - real).pow(2).mean().item(), real.var().item()

    before, constant = reward_mse()
    learner.train_model(train, rng)
    after, _ = reward_mse()
    assert after < 0.3 * constant, (before, after, constant)


# --- the script as a user runs it ------------------------------------------------------------------------------
def run_script(tmp_path, *flags):
    """The script as a user runs it, with runs under tmp_path/runs and wandb (if --track) offline in tmp_path."""
    env = dict(os.environ, WANDB_MODE="offline", WANDB_DIR=str(tmp_path), WANDB_SILENT="true")
    return subprocess.run([sys.executable, os.path.join(ROOT, "macd_mamujoco.py"), "--runs-dir",
                           str(tmp_path / "runs"), *flags], capture_output=True, text=True, cwd=ROOT, timeout=600, env=env)


def test_real_actions_greedy_takes_the_policy_mean_in_the_real_environment(tmp_path):
    """--real-actions greedy (the authors' worker): after --learning-starts the real actions are the policy's mean,
    here the box's centre exactly (an untrained actor with --actor-mean-init zero; no learning phase falls in the
    run); sampled actions (the default) are not. --real-noise 0.5 adds noise of that std to the greedy actions."""
    flags = ["--scenario", "Targets", "--agent-conf", "2x2", "--total-timesteps", "50", "--max-episode-steps", "20",
             "--learning-starts", "20", "--train-every", "1000", "--eval-interval", "0", "--save-model",
             "--actor-mean-init", "zero", "--hidden-dim", "32", "--deter-dim", "32", "--stoch-groups", "4",
             "--stoch-classes", "4", "--heads", "2", "--ff-dim", "64"]
    for real, noise in (("greedy", "0"), ("sampled", "0"), ("greedy", "0.5")):
        out = run_script(tmp_path / real / noise, *flags, "--real-actions", real, "--real-noise", noise)
        assert out.returncode == 0, out.stderr[-3000:]
        (run_dir,) = (tmp_path / real / noise / "runs").iterdir()
        replay = torch.load(run_dir / "checkpoint.pt", weights_only=True)["replay"]
        acted = replay["prev_act"][22:42]  # the second episode's actions: global steps 21-40, after the prefill
        assert replay["first"][21] == 1 and (replay["prev_act"][5:21].abs() > 0).all()  # the prefill: uniform
        assert torch.equal(acted, torch.zeros_like(acted)) == (real == "greedy" and noise == "0"), real
        if noise == "0.5":  # the greedy centre plus N(0, 0.5) (clipped at 2 std)
            assert 0.38 < acted.std().item() < 0.62 and acted.mean().abs().item() < 0.15


@pytest.mark.parametrize("extra,total", [
    (["--cf-horizon", "2", "--track"], 240),
    (["--cf-horizon", "0", "--adv-norm", "return-range", "--total-timesteps", "200", "--eval-interval", "100"], 200),
])
def test_smoke_run_writes_metrics(tmp_path, extra, total):
    out = run_script(tmp_path, *TINY_FLAGS, *extra)
    assert out.returncode == 0, out.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert ("--track" in extra) == (tmp_path / "wandb").is_dir()
    assert json.loads((run_dir / "args.json").read_text())["cf_horizon"] == int(extra[1])
    assert "macd_mamujoco.py" in (run_dir / "command.txt").read_text()
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    episodes = [r for r in rows if "charts/episodic_return" in r]
    updates = [r for r in rows if "losses/model" in r]
    assert [r["global_step"] for r in episodes] == [80, 160, 240][:total // 80]
    assert len(updates) == 2  # after the episodes ending at 80 and 160; none after the last one
    for key in ["losses/model_pred_state", "losses/model_pred_reward", "losses/model_pred_cont", "losses/model_dyn",
                "losses/model_rep", "losses/actor", "losses/critic", "credit/abs_adv_agent0", "credit/abs_adv_agent1",
                "time/model_s", "time/imagination_s", "time/counterfactual_s", "time/ppo_s"]:
        assert all(math.isfinite(r[key]) for r in updates), key
    assert "charts/SPS" in episodes[0]
    evals = [r for r in rows if "eval/episodic_return" in r]
    # at the first episode end after each multiple of --eval-interval (episodes end at 80, 160, 240), or at the end
    # of the run where that episode end never comes: 120 gives 160 and 240; 100 with a budget of 200 gives 160 and
    # 200, inside the third episode
    assert [r["global_step"] for r in evals] == [160, total]
    assert all(math.isfinite(r["eval/episodic_return"]) for r in evals)
    assert all(r["eval/episodic_length"] == 80 for r in evals)  # --max-episode-steps 80; HalfCheetah never terminates


@pytest.mark.parametrize("extra,branches", [
    (["--credit", "rmco"], 0),
    (["--credit", "coma", "--coma-samples", "2", "--world-model", "dide", "--state-error-episodes", "2",
      "--state-error-horizon", "10"], 5),
    (["--credit", "shapley", "--cf-horizon", "20", "--state-error-episodes", "1", "--state-error-horizon", "10"], 4),
])
def test_smoke_run_of_each_ablation(tmp_path, extra, branches):
    out = run_script(tmp_path, *TINY_FLAGS, *extra)
    assert out.returncode == 0, out.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    updates = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if "losses/model" in line]
    assert len(updates) == 2 and all(math.isfinite(r["losses/actor"]) for r in updates)
    # 1 imagination epoch x 2 PPO epochs x (2 x 8 start states x 4 imagined steps) x branches per start state
    assert all(r["credit/branch_rollouts"] == 2 * 64 * branches for r in updates)
    assert all(("losses/model_pred_obs" in r) == ("dide" in extra) != ("losses/model_pred_state" in r) for r in updates)
    if "--state-error-episodes" in extra:
        rows = (run_dir / "state_error.csv").read_text().splitlines()
        assert rows[0] == "horizon,mse,ci95,episodes,nmse,nmse_ci95" and len(rows) == 11
        assert all(math.isfinite(float(r.split(",")[1])) and float(r.split(",")[4]) > 0 for r in rows[1:])
        assert (run_dir / "state_error.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("flags,message", [
    (["--scenario", "Cheetah"], "unknown --scenario 'Cheetah'; choose from HalfCheetah, Ant"),
    (["--agent-conf", "3x2"], "--agent-conf '3x2' is not one of HalfCheetah's: 2x3, 6x1"),
    (["--cf-horizon", "-1"], "--cf-horizon must be >= 0"),
    (["--imag-batch-size", "0"], "--imag-batch-size must be > 0"),
    (["--coma-samples", "0"], "--coma-samples must be > 0"),
    (["--scenario", "Targets", "--agent-conf", "4"], "--agent-conf '4' is not NxA or NxA+L"),
    (["--scenario", "Targets", "--capture-video"], "Targets draws no video"),
    (["--adv-eps", "-1"], "--adv-eps must be >= 0"),
])
def test_bad_input_is_one_line_and_leaves_no_run_dir(tmp_path, flags, message):
    out = run_script(tmp_path, *flags)
    assert out.returncode != 0
    assert message in out.stderr and "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "runs").exists()


# --- reproducible, resumable, inspectable runs ---------------------------------------------------------------------
def metrics(run_dir):
    """metrics.jsonl without its wall-clock fields."""
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if not k.startswith("time/") and k != "charts/SPS"} for r in rows]


def start_script(tmp_path, *flags):
    return subprocess.Popen([sys.executable, os.path.join(ROOT, "macd_mamujoco.py"), "--runs-dir",
                             str(tmp_path / "runs"), *flags], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def test_sigterm_mid_iteration_stops_at_once_and_resume_reproduces_the_run(tmp_path):
    """SIGTERM during a training iteration (100 model updates): the run stops before the next update with the
    checkpoint of the episode end before that iteration, and the resumed run redoes the iteration with the same
    random numbers: its metrics are the uninterrupted run's."""
    flags = [*TINY_FLAGS, "--model-epochs", "100", "--save-model", "--checkpoint-interval", "0"]
    assert run_script(tmp_path / "a", *flags).returncode == 0
    (a,) = (tmp_path / "a" / "runs").iterdir()
    assert len(metrics(a)) == 7  # 3 episodes, 2 training iterations, 2 evaluations
    assert json.loads((a / "args.json").read_text())["device"] == ("cuda" if torch.cuda.is_available() else "cpu")
    proc = start_script(tmp_path / "c", *flags)
    _, err = sigterm_when_shown(proc)
    assert proc.returncode == 143 and "SIGTERM: stopping at the next update" in err, err[-2000:]
    (c,) = (tmp_path / "c" / "runs").iterdir()
    checkpoint = torch.load(c / "checkpoint.pt", weights_only=True)
    assert {"args", "learner", "replay", "rng", "counters"} <= checkpoint.keys()
    assert {"wm", "actor", "critic", "slow_critic", "wm_opt", "actor_opt", "critic_opt"} <= checkpoint["learner"].keys()
    assert checkpoint["episode_end_work"] and checkpoint["counters"]["global_step"] == 80  # before the 1st iteration
    kept = metrics(c)
    assert kept == metrics(a)[:1]  # the first episode; nothing of the interrupted iteration
    out = subprocess.run([sys.executable, os.path.join(ROOT, "macd_mamujoco.py"), "--resume", str(c)],
                         capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert metrics(c) == metrics(a)
    assert len((c / "command.txt").read_text().splitlines()) == 2
    assert_launches_recorded(c, 2)


def assert_launches_recorded(run_dir, launches: int, threads: int | None = None):
    """args.json holds every launch's code: this checkout's commit, whether its tracked files differ, the threads."""
    def git(*cmd):
        return subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    recorded = json.loads((run_dir / "args.json").read_text())["launches"]
    assert len(recorded) == launches
    dirty = git("status", "--porcelain", "--untracked-files=no") != ""
    for x in recorded:
        assert (x["commit"], x["dirty"]) == (git("rev-parse", "HEAD"), dirty) and x["threads"] >= 1
        assert threads is None or x["threads"] == threads
        assert x["cpu"].endswith(f", torch {torch.backends.cpu.get_cpu_capability()}") and x["gpu"] is None


def test_code_version_outside_a_checkout_reads_what_benchmark_passes(monkeypatch):
    """No git (a Ray worker's copy of the checkout): the commit and dirty flag benchmark.py passed, else None."""
    def no_git(*a, **k):
        raise OSError("no git")
    monkeypatch.setattr(macd_mamujoco.subprocess, "run", no_git)
    monkeypatch.delenv("MACD_COMMIT", raising=False)
    monkeypatch.delenv("MACD_DIRTY", raising=False)
    assert {k: v for k, v in macd_mamujoco.code_version(torch.device("cpu")).items() if k in ("commit", "dirty")} == \
        {"commit": None, "dirty": None}
    monkeypatch.setenv("MACD_COMMIT", "f" * 40)
    monkeypatch.setenv("MACD_DIRTY", "1")
    version = macd_mamujoco.code_version(torch.device("cpu"))
    assert (version["commit"], version["dirty"], version["threads"]) == ("f" * 40, True, torch.get_num_threads())


def test_code_version_names_the_cpu_from_proc_cpuinfo(monkeypatch):
    """The first processor's name, family and model, and torch's instruction set; no GPU on the CPU device."""
    cpuinfo = ("processor\t: 0\ncpu family\t: 25\nmodel\t\t: 17\nmodel name\t: AMD EPYC\n\n"
               "processor\t: 1\ncpu family\t: 6\nmodel\t\t: 143\nmodel name\t: other\n")
    real_open = open
    monkeypatch.setattr("builtins.open", lambda path, *a, **k: io.StringIO(cpuinfo) if path == "/proc/cpuinfo"
                        else real_open(path, *a, **k))
    version = macd_mamujoco.code_version(torch.device("cpu"))
    assert version["cpu"] == f"AMD EPYC, cpu family 25, model 17, torch {torch.backends.cpu.get_cpu_capability()}"
    assert version["gpu"] is None


def test_sigterm_during_the_end_of_run_evaluation_then_resume_redoes_it(tmp_path):
    """A budget of 200 ends inside the third episode (80 steps each) with an evaluation due at 200 (--eval-interval
    100). SIGTERM during that evaluation: exit 143, nothing of it logged, the checkpoint is the episode end at 160;
    the resumed run replays steps 161-200 and then evaluates at 200."""
    flags = [*TINY_FLAGS, "--total-timesteps", "200", "--eval-interval", "100", "--eval-episodes", "100",
             "--save-model", "--checkpoint-interval", "0"]
    proc = start_script(tmp_path, *flags)
    _, err = sigterm_when_shown(proc, shown=rb"200/200[^\r\n]*evaluation episode")
    assert proc.returncode == 143 and "SIGTERM: stopping at the next update" in err, err[-2000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["counters"]["global_step"] == 160
    kept = metrics(run_dir)
    assert [r["global_step"] for r in kept if "eval/episodic_return" in r] == [160]
    out = resume(run_dir)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = metrics(run_dir)
    assert rows[:len(kept)] == kept
    assert [(r["global_step"], "eval/episodic_return" in r) for r in rows[len(kept):]] == [(200, True)]


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("saved")
    out = run_script(tmp, *TINY_FLAGS, "--save-model")
    assert out.returncode == 0, out.stderr[-2000:]
    (run_dir,) = (tmp / "runs").iterdir()
    return run_dir


def resume(run_dir, *flags):
    return subprocess.run([sys.executable, os.path.join(ROOT, "macd_mamujoco.py"), "--resume", str(run_dir), *flags],
                          capture_output=True, text=True, cwd=ROOT, timeout=600)


def test_eval_only_with_video_and_state_error_on_a_saved_run(saved_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(saved_run, run_dir)
    before = (run_dir / "metrics.jsonl").read_text()
    out = resume(run_dir, "--eval-only", "--eval-episodes", "2", "--capture-video", "--state-error-episodes", "1",
                 "--state-error-horizon", "5")
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-2000:]
    (result,) = [json.loads(line) for line in (run_dir / "eval_only.jsonl").read_text().splitlines()]
    assert result["global_step"] == 240 and math.isfinite(result["eval/episodic_return"])
    assert (run_dir / "metrics.jsonl").read_text() == before  # evaluation only: no training, nothing appended
    import imageio.v2 as imageio

    with imageio.get_reader(str(run_dir / "videos" / "eval_only_240.mp4")) as video:
        frames = [frame for frame in video]
    assert len(frames) == 81 and frames[0].ndim == 3 and frames[0].std() > 0  # reset + 80 steps, not blank
    # the credit beside every frame: the panel drawn from the logged numbers (mp4 is lossy: close, not equal)
    table = np.loadtxt(run_dir / "videos" / "eval_only_240.mp4.credit.csv", delimiter=",", skiprows=1)
    assert table.shape == (80 * 2, 4) and np.isfinite(table).all() and (table[:, 3] > 0).all()
    credit, noise = table[:, 2].reshape(80, 2), table[:, 3].reshape(80, 2)
    scale = np.abs(credit).max() + noise.max()
    width = frames[0].shape[1] - CREDIT_PANEL
    for t in (0, 40):
        panel = frames[t][:, width:].astype(float)
        drawn = credit_panel(frames[t].shape[0], credit[t], noise[t], scale).astype(float)
        other = credit_panel(frames[t].shape[0], -credit[t], noise[t], scale).astype(float)
        assert np.abs(panel - drawn).mean() < 0.5 * np.abs(panel - other).mean(), t
    assert len((run_dir / "state_error.csv").read_text().splitlines()) == 6


@pytest.mark.parametrize("damage,flags,message", [
    ("truncate", [], "is corrupt, truncated or more than plain data"),
    ("garbage", [], "is corrupt, truncated or more than plain data"),
    ("code", [], "is corrupt, truncated or more than plain data"),  # a pickle that would run os.system
    (None, ["--hidden-dim", "64"], "was saved with --hidden-dim 32, but this run has 64"),
    ("remove", [], "checkpoint.pt does not exist"),
])
def test_bad_checkpoint_is_one_line_error(saved_run, tmp_path, damage, flags, message):
    run_dir = tmp_path / "run"
    shutil.copytree(saved_run, run_dir)
    path = run_dir / "checkpoint.pt"
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "garbage":
        path.write_bytes(os.urandom(4096))
    elif damage == "code":
        torch.save({"args": Exploit()}, path)
    elif damage == "remove":
        path.unlink()
    before = sorted(p.name for p in run_dir.iterdir())
    out = resume(run_dir, *flags)
    assert out.returncode != 0 and message in out.stderr, out.stderr[-2000:]
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in run_dir.iterdir()) == before and not (tmp_path / "pwned").exists()


class Exploit:
    def __reduce__(self):
        return os.system, ("touch pwned",)


def test_non_finite_updates_are_skipped_counted_and_stop_the_run():
    env = MaMuJoCo("HalfCheetah", "2x3", 0, max_episode_steps=5)
    learner = Learner(Args(**TINY, max_nonfinite=3), env, torch.device("cpu"))
    before = [p.clone() for p in learner.critic.parameters()]
    first = next(learner.critic.parameters())
    for _ in range(2):
        learner.step("critic", learner.critic_opt, learner.critic.parameters(), first.sum() * math.nan)
    assert all(torch.equal(p, q) for p, q in zip(before, learner.critic.parameters()))  # skipped
    learner.step("critic", learner.critic_opt, learner.critic.parameters(), first.sum())  # a finite one: resets
    assert learner.nonfinite == {"model": 0, "actor": 0, "critic": 2} and learner.nonfinite_in_a_row["critic"] == 0
    assert not torch.equal(before[0], first)
    with pytest.raises(FloatingPointError, match="3 non-finite critic updates in a row"):
        for _ in range(3):
            learner.step("critic", learner.critic_opt, learner.critic.parameters(), first.sum() * math.inf)


def test_run_that_diverges_stops_with_a_message_and_a_checkpoint(tmp_path):
    out = run_script(tmp_path, *TINY_FLAGS, "--model-lr", "1e20", "--max-nonfinite", "3")
    assert out.returncode == 1 and "Traceback" not in out.stderr
    assert "error: stopped at env step 80: 3 non-finite" in out.stderr.strip().splitlines()[-1]
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert (run_dir / "checkpoint.pt").exists()


def test_replay_state_round_trip_after_wrapping():
    rep = Replay(5, 1, 1, 1, 1)
    for t in range(7):  # wraps: holds steps 2..6, write position 2
        rep.add(obs=[[t]], state=[t], prev_act=[[t]], reward=t, cont=1.0, first=0.0)
    state = rep.state_dict(*rep.mark())
    assert state["reward"].tolist() == [2, 3, 4, 5, 6]  # oldest first
    for capacity in (5, 10):
        other = Replay(capacity, 1, 1, 1, 1)
        other.load_state_dict(state)
        assert other.size == 5 and other.pos == 5 % capacity
        a, b = (r.sample(np.random.default_rng(0), 8, 3, "cpu")["reward"] for r in (rep, other))
        assert torch.equal(a, b)  # the same sequences from the same generator


def test_replay_state_at_a_mark_puts_back_the_steps_written_over_since():
    """A run stopped inside an episode saves the buffer as it was at the episode end before (its boundary, where
    Replay.mark was taken): the steps written since are left out, and the steps they overwrote once the buffer had
    wrapped are put back, so that the resumed run redoes that episode on the buffer the uninterrupted run had."""
    def add(rep, t):
        rep.add(obs=[[t]], state=[t], prev_act=[[t]], reward=t, cont=1.0, first=0.0)
    rep = Replay(5, 1, 1, 1, 1)
    for t in range(7):  # full: steps 2..6 at slots 2, 3, 4, 0, 1
        add(rep, t)
    mark = rep.mark()
    for t in range(7, 10):  # half an episode more: steps 7..9 over steps 2..4
        add(rep, t)
    state = rep.state_dict(*mark)
    assert state["reward"].tolist() == [2, 3, 4, 5, 6] and state["obs"].flatten().tolist() == [2, 3, 4, 5, 6]
    rep = Replay(5, 1, 1, 1, 1)
    for t in range(3):  # not full at the mark: steps 0..2
        add(rep, t)
    mark = rep.mark()
    for t in range(3, 10):  # fills slots 3, 4, then over steps 0..2, then over the new steps 3, 4
        add(rep, t)
    assert rep.state_dict(*mark)["state"].flatten().tolist() == [0, 1, 2]
    assert rep.state_dict(*rep.mark())["reward"].tolist() == [5, 6, 7, 8, 9]  # a new mark: the buffer as it is


def test_plot_draws_mean_and_t_interval_over_seeds(tmp_path):
    for seed, values in ((1, [0.0, 2.0]), (2, [2.0, 4.0])):
        run_dir = tmp_path / f"run{seed}"
        run_dir.mkdir()
        (run_dir / "args.json").write_text(json.dumps({"seed": seed, "credit": "macd", "exp_name": "x"}))
        (run_dir / "metrics.jsonl").write_text("".join(json.dumps({"global_step": 10 * i, "charts/episodic_return": v})
                                                       + "\n" for i, v in enumerate(values)))
    out = subprocess.run([sys.executable, os.path.join(ROOT, "plot.py"), str(tmp_path / "run1"), str(tmp_path / "run2"),
                          "--group-by", "credit", "--out", str(tmp_path / "c.png")], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    # at step 10: mean of 2 and 4 = 3; t_{0.975, 1} * std(2, 4) / sqrt(2) = 12.706 * 1
    assert "credit=macd: 2 runs, charts/episodic_return at env steps 10: 3 +- 12.71" in out.stdout
    assert (tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"
    # two grouping flags; --window 10: each run's mean over steps 0-10 (1 and 3), then mean 2 and the same interval
    out = subprocess.run([sys.executable, os.path.join(ROOT, "plot.py"), str(tmp_path / "run1"), str(tmp_path / "run2"),
                          "--group-by", "credit", "exp-name", "--window", "10", "--out", str(tmp_path / "w.png")],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "credit=macd, exp_name=x: 2 runs, charts/episodic_return mean over env steps 0-10: 2 +- 12.71" in out.stdout
    # Fig. 5b: each run's state_error.csv, error against the imagination horizon
    for seed, errors in ((1, [1.0, 3.0]), (2, [2.0, 5.0])):
        (tmp_path / f"run{seed}" / "state_error.csv").write_text(
            "horizon,mse,ci95,episodes,nmse,nmse_ci95\n" + "".join(f"{k + 1},{e},0,1,{e / 2},0\n"
                                                                 for k, e in enumerate(errors)))
    out = subprocess.run([sys.executable, os.path.join(ROOT, "plot.py"), str(tmp_path / "run1"), str(tmp_path / "run2"),
                          "--metric", "state_error", "--out", str(tmp_path / "e.png")], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "exp_name=x: 2 runs, state_error at imagination horizon 2: 4 +- 12.71" in out.stdout
    out = subprocess.run([sys.executable, os.path.join(ROOT, "plot.py"), str(tmp_path / "run1"), str(tmp_path / "run2"),
                          "--metric", "state_error", "--at", "1.5", "--out", str(tmp_path / "e.png")],
                         capture_output=True, text=True)
    # at horizon 1.5 the runs interpolate to 2 and 3.5: mean 2.75, 12.706 * std(2, 3.5) / sqrt(2) = 12.706 * 0.75
    assert "exp_name=x: 2 runs, state_error at imagination horizon 1.5: 2.75 +- 9.529" in out.stdout
    out = subprocess.run([sys.executable, os.path.join(ROOT, "plot.py"), str(tmp_path / "run1"), str(tmp_path / "run2"),
                          "--metric", "state_error_nmse", "--out", str(tmp_path / "n.png")], capture_output=True, text=True)
    assert "exp_name=x: 2 runs, state_error_nmse at imagination horizon 2: 2 +- 6.353" in out.stdout
    # --eval-only: each run scored by the last row of its eval_only.jsonl (5 and 7), not by its curve
    command = [sys.executable, os.path.join(ROOT, "plot.py"), str(tmp_path / "run1"), str(tmp_path / "run2"),
               "--eval-only", "--out", str(tmp_path / "f.png")]
    out = subprocess.run(command, capture_output=True, text=True)
    assert out.returncode == 1 and out.stderr.startswith(f"error: {tmp_path / 'run1'} has no eval_only.jsonl")
    for seed, final in ((1, 5.0), (2, 7.0)):
        (tmp_path / f"run{seed}" / "eval_only.jsonl").write_text(
            "".join(json.dumps({"global_step": 20, "charts/episodic_return": v}) + "\n" for v in (0.0, final)))
    out = subprocess.run(command, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "2 runs, charts/episodic_return of the final checkpoint (eval_only.jsonl): 6 +- 12.71" in out.stdout


def test_plot_robust_statistics_by_hand(tmp_path):
    """IQM and probability of improvement (rliable) beside the mean, on final scores chosen so that they disagree
    with it: MACD 0, 1, 2, 3, 10 (mean 3.2, IQM mean(1, 2, 3) = 2) against RMCO 1.5, 2.5, 3.5, 4.5 (mean 3, IQM
    mean(2.5, 3.5) = 3); P(MACD > RMCO) counts the pairs a MACD run wins: 0 + 0 + 1 + 2 + 4 of 20 = 0.35."""
    dirs = []
    for credit, finals in (("macd", [0, 1, 2, 3, 10]), ("rmco", [1.5, 2.5, 3.5, 4.5])):
        for seed, v in enumerate(finals):
            run_dir = tmp_path / f"{credit}{seed}"
            run_dir.mkdir()
            (run_dir / "args.json").write_text(json.dumps({"seed": seed, "credit": credit}))
            (run_dir / "metrics.jsonl").write_text(json.dumps({"global_step": 10, "m": v}) + "\n")
            dirs.append(str(run_dir))
    out = subprocess.run([sys.executable, os.path.join(ROOT, "plot.py"), *dirs, "--metric", "m", "--group-by",
                          "credit", "--bootstrap-reps", "500", "--out", str(tmp_path / "p.png")],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert "credit=macd: 5 runs, m at env steps 10: 3.2 +- " in out.stdout
    stats = {line.split(" [")[0]: [float(x) for x in line.split(" [")[1].rstrip("]").split(", ")] for line in lines
             if " [" in line}
    assert set(stats) == {"credit=macd: IQM 2", "credit=rmco: IQM 3", "P(credit=macd > credit=rmco) = 0.35"}
    for (lo, hi), point in zip(stats.values(), (2, 3, 0.35)):
        assert lo <= point <= hi


def test_plot_keeps_the_latest_launch_of_steps_a_resume_redid(tmp_path):
    """A run killed after its last checkpoint redoes those steps when resumed: metrics.jsonl then holds steps 0, 10,
    20, 10, 20 (appended, never truncated), and the curve is 0, 10', 20' (increasing, the resumed launch's values)."""
    (tmp_path / "args.json").write_text("{}")
    rows = [(0, 1.0), (10, 2.0), (20, 3.0), (10, 5.0), (20, 6.0)]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps({"global_step": s, "m": v}) + "\n" for s, v in rows))
    _, steps, values = read_run(str(tmp_path), "m")
    assert steps.tolist() == [0, 10, 20] and values.tolist() == [1.0, 5.0, 6.0]


def test_plot_sums_metrics_joined_by_plus(tmp_path):
    """--metric a+b: the sum of a and b in each row that has both (a row with a alone is no point)."""
    (tmp_path / "args.json").write_text("{}")
    rows = [{"global_step": 0, "a": 1.0}, {"global_step": 10, "a": 1.0, "b": 2.5},
            {"global_step": 20, "a": 3.0, "b": 4.0}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))
    _, steps, values = read_run(str(tmp_path), "a+b")
    assert steps.tolist() == [10, 20] and values.tolist() == [3.5, 7.0]


def test_plot_per_agent_draws_a_panel_per_agent_and_marks_the_lazy_ones(tmp_path):
    """--per-agent: --metric is a prefix, each agent i a panel of <metric><i> with its own summary; the last L agents
    of a known-answer conf NxA+L are the lazy ones."""
    for seed, scale in ((1, 1.0), (2, 3.0)):
        run_dir = tmp_path / f"run{seed}"
        run_dir.mkdir()
        (run_dir / "args.json").write_text(json.dumps({"seed": seed, "credit": "macd", "exp_name": "x",
                                                       "scenario": "Targets", "agent_conf": "2x2+1"}))
        rows = [{"global_step": 10 * k, **{f"credit/snr_agent{i}": scale * i for i in range(3)}} for k in range(2)]
        (run_dir / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))
    out = subprocess.run([sys.executable, os.path.join(ROOT, "plot.py"), str(tmp_path / "run1"), str(tmp_path / "run2"),
                          "--metric", "credit/snr_agent", "--per-agent", "--out", str(tmp_path / "a.png")],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    for i in range(3):  # agent i: i and 3 i, mean 2 i
        assert f"exp_name=x: 2 runs, credit/snr_agent{i} at env steps 10: {2 * i:g} +-" in out.stdout
    # the lazy agent 2 over the working agents 0 and 1: 2 / 0.5 in both runs (scale cancels)
    assert "exp_name=x: lazy / working agents' credit/snr_agent<i>, per run: 4.00 4.00; mean 4 +- 0" in out.stdout
    assert (tmp_path / "a.png").read_bytes()[:4] == b"\x89PNG"
    assert list(lazy_agents({"scenario": "Targets", "agent_conf": "4x2+2"})) == [4, 5]
    assert list(lazy_agents({"backend": "targets", "map_name": "4x5+2"})) == [4, 5]
    assert list(lazy_agents({"scenario": "HalfCheetah", "agent_conf": "2x3"})) == []
    out = subprocess.run([sys.executable, os.path.join(ROOT, "plot.py"), str(tmp_path / "run1"), "--metric",
                          "credit/abs_adv_agent", "--per-agent", "--out", str(tmp_path / "b.png")],
                         capture_output=True, text=True)
    assert out.returncode == 1 and "has no 'credit/abs_adv_agent'<i>" in out.stderr and "Traceback" not in out.stderr


def test_state_error_normalised_by_the_variance_of_the_scored_states(tmp_path):
    """state_error.csv by hand: errors 1, 3 and 3, 5 over two episodes at horizons 1, 2, state variance 2."""
    write_state_error(str(tmp_path), np.array([[1.0, 3.0], [3.0, 5.0]]), 2.0, "CIDE")
    rows = (tmp_path / "state_error.csv").read_text().splitlines()
    # mean 2 and 4; 95% interval 1.96 * std (1, population) / sqrt(2) = 1.38593; nmse = mean / 2
    assert rows == ["horizon,mse,ci95,episodes,nmse,nmse_ci95", "1,2,1.38593,2,1,0.692965", "2,4,1.38593,2,2,0.692965"]


def test_dide_maps_local_observations_onto_the_global_state():
    """Fig. 5b for DIDE: the observation -> state map of the world model, fed the true local observations, gives
    back the true global state (entries seen by several agents averaged)."""
    for conf in ("2x3", "6x1"):
        env = MaMuJoCo("HalfCheetah", conf, 0, max_episode_steps=5)
        learner = Learner(Args(**TINY, world_model="dide"), env, torch.device("cpu"))
        obs, state = env.reset(seed=0)
        obs, state, *_ = env.step(np.ones((env.n_agents, env.act_dim), np.float32) * 0.5)
        mapped = torch.as_tensor(obs).flatten() @ learner.wm.obs_to_state
        assert torch.allclose(mapped, torch.as_tensor(state), atol=1e-6)


def test_bf16_precision_autocasts_only_the_gradient_free_rollouts():
    env = MaMuJoCo("HalfCheetah", "2x3", 0, max_episode_steps=5)
    learner = Learner(Args(**TINY, precision="bf16", seq_len=8, imag_batch_size=2, imag_horizon=3), env, torch.device("cpu"))
    seen = []
    img_step = learner.wm.img_step

    def spy(*a, **k):
        seen.append(torch.is_autocast_enabled("cpu"))
        return img_step(*a, **k)

    learner.wm.img_step = spy
    d = learner.imagination_batch(fill_replay(env, 30), np.random.default_rng(0))
    adv, _ = learner.advantages(d)
    assert seen and all(seen)  # imagination and counterfactual steps ran under bf16 autocast ...
    assert all(v.dtype in (torch.float32, torch.bool) for v in d.values()) and adv.dtype == torch.float32
    learner.ppo_update(d, adv, torch.arange(len(adv)))  # ... and the updates take fp32 inputs outside it
    assert not torch.is_autocast_enabled("cpu")


def test_credit_panel_draws_the_numbers_it_is_given():
    """Each agent's bar runs from the centre line by credit / scale of the half width (blue above 0, red below):
    its pixels, counted in the panel, give back the number."""
    credit, noise, scale, height = np.array([0.5, -0.25, 0.0]), np.array([0.1, 0.1, 0.0]), 1.0, 200
    panel = credit_panel(height, credit, noise, scale)
    assert panel.shape == (height, CREDIT_PANEL, 3)
    half, row = CREDIT_PANEL // 2 - 10, height / 4
    for i, a in enumerate(credit):
        y = int(row * (i + 0.7)) + 4  # the middle of agent i's bar
        blue = (panel[y] == (0, 0, 255)).all(-1).sum()
        red = (panel[y] == (255, 0, 0)).all(-1).sum()
        assert (blue, red) == ((round(a * half) + 1, 0) if a >= 0 else (0, round(-a * half) + 1)), i


def test_plot_exports_runs_in_marl_evals_layout(tmp_path):
    """--marl-eval: the committed second-round runs read back as environment / task / algorithm (the paper's names)
    / seed_<s> / step_k, each step the evaluation's step and mean as a one-value list, absolute metrics from the final
    checkpoint's evaluation where the run has one, else from its last evaluation."""
    runs = sorted(glob.glob(os.path.join(ROOT, "results", "paper_round2", "fig4_credit_chc", "runs", "*")))
    runs += sorted(glob.glob(os.path.join(ROOT, "results", "paper_round2", "table1_2s3z_csmax", "runs", "*")))
    shutil.copytree(runs[0], tmp_path / "macd1")  # HalfCheetah MACD seed 1, with an evaluation of its checkpoint
    (tmp_path / "macd1" / "eval_only.jsonl").write_text(json.dumps({"eval/episodic_return": 1.0}) + "\n" +
                                                        json.dumps({"eval/episodic_return": 7.5}) + "\n")
    out = subprocess.run([sys.executable, os.path.join(ROOT, "plot.py"), str(tmp_path / "macd1"), *runs[1:],
                          "--marl-eval", str(tmp_path / "e.json")], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    data = json.loads((tmp_path / "e.json").read_text())
    assert {e: {t: {a: sorted(r) for a, r in v.items()} for t, v in x.items()} for e, x in data.items()} == {
        "MaMuJoCo": {"HalfCheetah_2x3": {m: ["seed_1", "seed_2", "seed_3"] for m in ("MACD", "MACD-RMCO")}},
        "SMAX": {"2s3z": {m: ["seed_1", "seed_2", "seed_3"] for m in ("MACD", "MACD-RMCO")}}}
    for run_dir, (env, task, algorithm, seed) in ((runs[0], ("MaMuJoCo", "HalfCheetah_2x3", "MACD", 1)),
                                                  (runs[-1], ("SMAX", "2s3z", "MACD-RMCO", 3))):
        rows = [r for r in map(json.loads, open(os.path.join(run_dir, "metrics.jsonl"))) if "eval/episodic_return" in r]
        run = data[env][task][algorithm][f"seed_{seed}"]
        steps = [run[f"step_{k}"] for k in range(len(rows))]
        assert len(run) == len(rows) + 1 and [s["step_count"] for s in steps] == [r["global_step"] for r in rows]
        assert [s["return"] for s in steps] == [[r["eval/episodic_return"]] for r in rows]
        if env == "SMAX":  # the sampled win rate (Table 1's measure) and the greedy one beside it
            assert [s["win_rate"] for s in steps] == [[r["eval/win_rate"]] for r in rows]
            assert run["absolute_metrics"]["greedy_win_rate"] == [rows[-1]["eval/greedy_win_rate"]]
        else:
            assert run["absolute_metrics"] == {"return": [7.5]}  # the last row of eval_only.jsonl
    out = subprocess.run([sys.executable, os.path.join(ROOT, "plot.py"), runs[0], str(tmp_path / "macd1"),
                          "--marl-eval", str(tmp_path / "e.json")], capture_output=True, text=True)
    assert out.returncode == 1 and "a second run of seed 1 in its group" in out.stderr and "Traceback" not in out.stderr


def test_plot_names_methods_draws_each_run_and_the_published_points(tmp_path):
    """--group-by method: the paper's names; each run a thin line beside its group's mean; --published: the points
    of the runs' task and metric as marks (one per source, in a legend beside the axes, over none of them),
    those far beyond the runs printed only."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import plot

    dirs = []
    for credit, model in (("macd", "cide"), ("rmco", "cide"), ("macd", "dide")):
        for seed in (1, 2):
            run_dir = tmp_path / f"{credit}{model}{seed}"
            run_dir.mkdir()
            (run_dir / "args.json").write_text(json.dumps({"seed": seed, "credit": credit, "world_model": model,
                                                           "scenario": "HalfCheetah", "agent_conf": "2x3"}))
            (run_dir / "metrics.jsonl").write_text("".join(json.dumps({"global_step": s, "m": seed * s}) + "\n"
                                                           for s in (0, 100)))
            dirs.append(str(run_dir))
    (tmp_path / "p.csv").write_text("env_id,metric,steps,value,source,setting\n"
                                    "HalfCheetah/2x3,m,100,50,MARIE,v2\nHalfCheetah/2x3,m,200,90,MARIE,v2\n"
                                    "HalfCheetah/2x3,m,1000,400,MARIE,v2\nHalfCheetah/2x3,other,100,1,MAMBA,v2\n"
                                    "Ant/2x4,m,100,3,MAMBA,v2\n")
    p = plot.Plot(runs=dirs, metric="m", group_by=["method"], published=str(tmp_path / "p.csv"))
    groups, _, first = plot.load_groups(p, "m")
    assert sorted(groups) == ["MACD", "MACD-DIDE", "MACD-RMCO"]
    points = plot.published_points(p.published, plot.task_id(first), "m")
    assert [(r["steps"], r["value"]) for r in points] == [(100, 50), (200, 90), (1000, 400)]
    fig, ax = plt.subplots()
    plot.draw(ax, p, "m", groups, {}, "env steps")
    assert len(ax.lines) == 3 * (1 + 2)  # each group's mean and its two runs
    assert sorted(line.get_ydata()[-1] for line in ax.lines[1:3]) == [100, 200]  # MACD's seeds 1 and 2 at step 100
    assert plot.draw_published(ax, points, last_step=100)
    (marks,) = ax.lines[9:]
    assert marks.get_label() == "MARIE, published" and list(marks.get_xdata()) == [100, 200]
    fig.canvas.draw()  # the legend lies right of the axes, so it can hide no mark
    assert ax.get_legend().get_window_extent().x0 > ax.get_window_extent().x1
    assert not plot.draw_published(ax, points[2:], last_step=100)  # only a far point: nothing drawn
    plt.close(fig)
