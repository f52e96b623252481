"""The mechanisms whose silent failure ruins learning, checked by hand in both scripts: the PPO ratio against the
old policy, the entropy bonus's sign, the slow critic's EMA, the filter's reset at episode starts, the termination
weights, the advantage normalisation and the common random numbers of the counterfactual branches."""
import collections
import contextlib
import copy
import math
import os
import sys
import traceback

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import macd_mamujoco  # noqa: E402
import macd_smac  # noqa: E402
from envs.smac import make_env as make_smac_env  # noqa: E402
from envs.targets import DiscreteTargets, Targets  # noqa: E402

TINY = dict(hidden_dim=32, deter_dim=32, stoch_groups=4, stoch_classes=4, heads=2, ff_dim=64, twohot_bins=41,
            seq_len=6, imag_batch_size=3, imag_horizon=4)
MODULES = [macd_mamujoco, macd_smac]


def setup(module, steps=60, seed=0, **kw):
    """A learner of `module` on a small known-answer task and a replay of random actions (episodes of 25 steps)."""
    torch.manual_seed(seed)
    discrete = module is macd_smac
    env = DiscreteTargets("2x3", seed=seed) if discrete else Targets("2x2")
    learner = module.Learner(module.Args(**(TINY | kw)), env, torch.device("cpu"))
    replay = module.Replay(steps + 10, env.n_agents, env.obs_dim, env.act_dim, env.state_dim)
    rng = np.random.default_rng(seed)
    zero = np.zeros((env.n_agents, env.act_dim), np.float32)
    extra = {}
    while replay.size < steps:
        out = env.reset() if discrete else env.reset(seed=int(rng.integers(1 << 30)))
        obs, state, *rest = out
        if discrete:
            extra = {"avail": rest[0]}
        replay.add(obs=obs, state=state, prev_act=zero, reward=0.0, cont=1.0, first=1.0, **extra)
        done = False
        while not done:
            if discrete:
                a = np.eye(env.n_actions, dtype=np.float32)[rng.integers(0, env.n_actions, env.n_agents)]
                obs, state, avail, r, term, trunc, _ = env.step(a.argmax(-1))
                extra = {"avail": avail}
            else:
                a = rng.uniform(-1, 1, (env.n_agents, env.act_dim)).astype(np.float32)
                obs, state, r, term, trunc = env.step(a)
            replay.add(obs=obs, state=state, prev_act=a, reward=r, cont=float(not term), first=0.0, **extra)
            done = term or trunc
    return learner, replay, rng


def actor_logp(module, learner, d):
    x = torch.cat([d["h"], d["z"]], -1)
    extra = (d["avail"],) if module is macd_smac else ()
    with torch.no_grad():
        return learner.actor.log_prob_entropy(x, d["u"], *extra)


@pytest.mark.parametrize("module", MODULES)
def test_ppo_ratio_is_taken_against_the_policy_that_imagined(module):
    """Eq. 12's rho = pi_new / pi_old: after one update, the second update's ratios and surrogate are those of the
    current actor against the stored log-probabilities of the imagining actor, by hand."""
    learner, replay, rng = setup(module, actor_lr=3e-2)
    d = learner.imagination_batch(replay, rng)
    B, N = d["logp"].shape
    adv, mb = torch.randn(B, N), torch.arange(B)
    first = learner.ppo_update(d, adv, mb)
    assert first["losses/clipfrac"] == 0.0  # the imagining actor itself: every ratio is 1
    logp = actor_logp(module, learner, d)[0]
    ratio = (logp - d["logp"]).exp()
    clipped = torch.min(ratio * adv, ratio.clamp(0.8, 1.2) * adv).sum(-1)
    second = learner.ppo_update(d, adv, mb)
    assert second["losses/clipfrac"] == pytest.approx(((ratio - 1).abs() > 0.2).float().mean().item())
    assert second["losses/clipfrac"] > 0.05  # the first update moved the policy: the trust region is in play
    assert second["losses/actor"] == pytest.approx(-(d["weight"] * clipped).mean().item(), rel=1e-4)


@pytest.mark.parametrize("module", MODULES)
def test_entropy_bonus_raises_the_entropy(module):
    """With zero advantages, an update follows the entropy bonus alone: the policy's entropy goes up."""
    learner, replay, rng = setup(module, actor_lr=1e-2, ent_coef=0.1)
    d = learner.imagination_batch(replay, rng)
    before = actor_logp(module, learner, d)[1].mean()
    for _ in range(3):
        learner.ppo_update(d, torch.zeros_like(d["logp"]), torch.arange(len(d["logp"])))
    assert actor_logp(module, learner, d)[1].mean() > before + 0.01


def test_mamujoco_entropy_weight_stays_constant_by_default():
    """The authors' MaMuJoCo counterfactual learner never anneals its 0.01 (REFERENCE.md section 2)."""
    learner, replay, rng = setup(macd_mamujoco)
    d = learner.imagination_batch(replay, rng)
    learner.ppo_update(d, torch.zeros_like(d["logp"]), torch.arange(len(d["logp"])))
    assert learner.ent_coef == 0.01 and macd_mamujoco.Args().ent_decay == 1.0
    assert macd_smac.Args().ent_decay == 0.99998  # their SMAC learner does anneal


@pytest.mark.parametrize("module", MODULES)
def test_slow_critic_moves_by_its_ema_fraction(module):
    learner, replay, rng = setup(module, critic_lr=1e-2)
    d = learner.imagination_batch(replay, rng)
    slow = [p.clone() for p in learner.slow_critic.parameters()]
    learner.ppo_update(d, torch.zeros_like(d["logp"]), torch.arange(len(d["logp"])))
    fast = list(learner.critic.parameters())
    assert any(not torch.equal(p, q) for p, q in zip(slow, fast))  # the critic moved
    for old, new, p in zip(slow, learner.slow_critic.parameters(), fast):
        assert torch.allclose(new, 0.98 * old + 0.02 * p, atol=1e-7)


@pytest.mark.parametrize("module", MODULES)
def test_filter_starts_afresh_at_an_episode_start_inside_a_sequence(module):
    """observe() over a replayed sequence with an episode start at step k: from k on, the deterministic state h and
    the posterior equal those of a filter started at k."""
    learner, replay, _ = setup(module)
    starts = np.flatnonzero(replay.data["first"][:replay.size])
    k = 7
    s = starts[1] - k  # a window whose step k is the second episode's first step
    batch = {key: torch.as_tensor(v[s:s + 20])[:, None] for key, v in replay.data.items()}
    assert batch["first"][k] == 1 and batch["first"][:k].sum() == 0
    wm = learner.wm
    with torch.no_grad():
        h, _, prior, post = wm.observe(batch["obs"], batch["prev_act"], batch["first"])
        h2, _, prior2, post2 = wm.observe(batch["obs"][k:], batch["prev_act"][k:], batch["first"][k:])
    assert not torch.allclose(h[k - 1], h2[0], atol=1e-3)  # the state before the start is another one ...
    assert torch.allclose(h[k], h2[0], atol=1e-6) and torch.allclose(post[k], post2[0], atol=1e-5)  # ... reset


def test_imagination_weights_by_hand():
    start = torch.tensor([1.0, 0.0, 0.5])
    cont = torch.tensor([[0.9, 1.0, 1.0], [0.8, 1.0, 0.5], [0.1, 0.1, 0.1]])  # c_1..c_3 predicted at x_1..x_3
    w = macd_mamujoco.imagination_weights(start, cont)
    assert torch.allclose(w, torch.tensor([[1.0, 0.0, 0.5], [0.9, 0.0, 0.5], [0.72, 0.0, 0.25]]))
    assert torch.equal(macd_smac.imagination_weights(start, cont), w)


@pytest.mark.parametrize("module", MODULES)
def test_rollouts_from_terminal_start_states_carry_no_weight(module):
    learner, replay, rng = setup(module)
    replay.data["cont"][:] = 0.0  # every stored state terminal
    d = learner.imagination_batch(replay, rng)
    assert torch.equal(d["weight"], torch.zeros_like(d["weight"]))
    replay.data["cont"][:] = 1.0
    d = learner.imagination_batch(replay, rng)
    start = d["weight"].view(TINY["imag_horizon"], -1)[0]
    assert torch.equal(start, torch.ones_like(start))


@pytest.mark.parametrize("module", MODULES)
def test_cf_every_imag_epoch_computes_eq9_once_per_imagination_epoch(module):
    """--cf-every ppo-epoch (Algorithm 1) recomputes the advantages in each of the 3 PPO epochs; imag-epoch (the
    authors' SMAC learner) once per imagination epoch, and its PPO epochs all use that one computation."""
    for cf_every, computations in (("ppo-epoch", 2 * 3), ("imag-epoch", 2)):
        learner, replay, rng = setup(module, imag_epochs=2, ppo_epochs=3, cf_every=cf_every, credit_noise_states=0)
        seen, advantages, updates = [], learner.advantages, learner.ppo_update
        learner.advantages = lambda d, stage: seen.append(advantages(d, stage)[0].clone()) or (seen[-1], 7)
        used = []
        learner.ppo_update = lambda d, adv, mb: used.append(adv) or updates(d, adv, mb)
        logs = learner.train_policy(replay, rng, {})
        assert len(seen) == computations and logs[-1]["credit/branch_rollouts"] == 7 * computations
        if cf_every == "imag-epoch":  # the same normalised advantages in every PPO epoch of an imagination epoch
            per_epoch = len(used) // 2
            assert all(adv is used[0] for adv in used[:per_epoch]) and used[per_epoch] is not used[0]


@pytest.mark.parametrize("module", MODULES)
def test_normalize_advantages_by_hand(module):
    adv = torch.tensor([[1.0, 0.0], [3.0, 0.0], [2.0, 0.0], [6.0, 0.0]])  # agent 1 has no effect
    targets = torch.linspace(0, 100, 101)
    std = adv.std().item()  # over all entries: 1, 3, 2, 6 and four zeros
    out, scale = module.normalize_advantages(adv, targets, "std", 1e-4)
    assert scale == pytest.approx(std + 1e-4) and torch.allclose(out, (adv - 1.5) / (std + 1e-4))
    out, _ = module.normalize_advantages(adv, targets, "agent-std", 1e-4)
    assert torch.allclose(out[:, 0], (adv[:, 0] - 3.0) / (std + 1e-4)) and torch.equal(out[:, 1], torch.zeros(4))
    out, scale = module.normalize_advantages(adv, targets, "return-range", 1e-4)
    assert scale == pytest.approx(90.0) and torch.allclose(out, adv / 90.0)
    assert module.normalize_advantages(adv, targets / 1000, "return-range", 1e-4)[1] == 1.0  # never magnified


@pytest.mark.parametrize("module", MODULES)
def test_counterfactual_branches_share_every_random_number(module):
    """Branches whose first joint actions are equal must get equal Q, whatever the rollout samples after them
    (latents, actions, and in macd_smac the imagined available actions); the rollouts themselves are random."""
    learner, _, _ = setup(module)
    wm, N = learner.wm, 2
    S = wm.groups * wm.classes
    with torch.no_grad():
        for head in (wm.reward_head, learner.slow_critic.head):  # not the zero init: Q of order 1
            torch.nn.init.normal_(head[-1].weight, std=0.3)
        if module is macd_smac:
            torch.nn.init.normal_(wm.avail_head[-1].weight, std=1.0)  # imagined availability is random
    h = torch.randn(16, N, wm.deter_dim)
    z = wm.sample(wm.probs(torch.randn(16, N, S)))
    a = torch.zeros(16, N, wm.comm.embed[0].in_features - S - N)
    first = module.coalition_actions(a, module.macd_coalitions(N)[0], 0.0)  # three branches, all the same
    q1, q2 = (module.counterfactual_q(wm, learner.actor, learner.slow_critic, h, z, first, 4, 0.99) for _ in range(2))
    assert (q1 - q1[:, :1]).abs().max() < 1e-5
    assert (q1 - q2).abs().max() > 0.05


def test_smac_imagination_starts_from_the_real_available_actions():
    """At the replayed start states the real mask is known and used; later steps sample the predicted Bernoulli."""
    learner, _, _ = setup(macd_smac)
    wm = learner.wm
    with torch.no_grad():  # the predictor says: action 0 is never available, the others always
        wm.avail_head[-1].weight.zero_()
        wm.avail_head[-1].bias.fill_(8.0)
        wm.avail_head[-1].bias[0] = -8.0
    h, z = torch.randn(200, 2, wm.deter_dim), wm.sample(wm.probs(torch.randn(200, 2, 16)))
    real = torch.zeros(200, 2, 3, dtype=torch.bool)
    real[..., 0] = True  # the real mask: only action 0
    traj = macd_smac.imagine(wm, learner.actor, h, z, 3, real)
    assert (traj["a"][0].argmax(-1) == 0).all() and torch.equal(traj["avail"][0], real)
    assert (traj["a"][1:].argmax(-1) != 0).all()


def test_smac_imagined_availability_is_sampled_not_thresholded():
    learner, _, _ = setup(macd_smac)
    wm = learner.wm
    with torch.no_grad():  # probability sigmoid(-1) = 0.27 for action 2, action 0 the likeliest (always kept)
        wm.avail_head[-1].weight.zero_()
        wm.avail_head[-1].bias.copy_(torch.tensor([3.0, -8.0, -1.0]))
    h, z = torch.randn(4000, 2, wm.deter_dim), wm.sample(wm.probs(torch.randn(4000, 2, 16)))
    avail = wm.avail(h, z).float().mean((0, 1))
    assert avail[0] == 1.0 and avail[1] < 0.01 and avail[2] == pytest.approx(1 / (1 + math.e), abs=0.02)


def test_smac_attack_chances_survive_in_imagination_on_real_smax_data():
    """A world model trained briefly (150 updates) on random SMAX 3m battles: of the attacks really available one
    step after a replayed state, the imagined mask (one prior step ahead) keeps the predicted probability's share,
    about 21 %, where a 0.5 threshold kept 0.6 % (as on 2s3z, docs/method.md)."""
    env = make_smac_env("3m", "smax", seed=0)
    torch.manual_seed(0)
    args = macd_smac.Args(**(TINY | dict(seq_len=16, model_batch_size=16, model_epochs=150, model_lr=1e-3)))
    learner = macd_smac.Learner(args, env, torch.device("cpu"))
    replay = macd_smac.Replay(3000, env.n_agents, env.obs_dim, env.act_dim, env.state_dim)
    rng = np.random.default_rng(0)
    zero = np.zeros((env.n_agents, env.act_dim), np.float32)
    while replay.size < 2900:
        obs, state, avail = env.reset()
        replay.add(obs=obs, state=state, prev_act=zero, reward=0.0, cont=1.0, first=1.0, avail=avail)
        done = False
        while not done:
            a = np.eye(env.act_dim, dtype=np.float32)[[rng.choice(np.flatnonzero(row)) for row in avail]]
            obs, state, avail, r, term, trunc, _ = env.step(a.argmax(-1))
            replay.add(obs=obs, state=state, prev_act=a, reward=r, cont=float(not term), first=0.0, avail=avail)
            done = term or trunc
    learner.train_model(replay, rng)
    batch = replay.sample(np.random.default_rng(1), 64, 16, "cpu")
    wm = learner.wm
    with torch.no_grad():
        h, z = wm.observe(batch["obs"], batch["prev_act"], batch["first"])[:2]
        h1, z1 = wm.img_step(h[:-1], z[:-1], batch["prev_act"][1:])  # one prior step, with the real actions
        imagined = wm.avail(h1, z1)
        prob = torch.sigmoid(macd_smac.per_agent(wm.avail_head, torch.cat([h1, z1], -1)))
    real = batch["avail"][1:] > 0
    real[..., :env.first_attack] = False  # the attacks only
    keep = (batch["first"][1:] == 0)[..., None, None] & real
    assert keep.sum() > 100
    survive = imagined[keep].float().mean().item()
    assert survive > 0.15 and survive == pytest.approx(prob[keep].mean().item(), abs=0.05), survive


@pytest.mark.parametrize("module", MODULES)
def test_layernorm_gru_by_hand(module):
    """--gru layernorm: DreamerV3's cell, h' = u c + (1 - u) h with [r, c, u] = LayerNorm(W [x, h]), c = tanh(sig(r) c),
    u = sig(u - 1)."""
    learner = setup(module, gru="layernorm")[0]
    cell = learner.wm.gru
    assert isinstance(cell, module.LayerNormGRUCell)
    x, h = torch.randn(5, 32), torch.randn(5, 32)
    with torch.no_grad():
        r, c, u = torch.nn.functional.layer_norm(torch.cat([x, h], -1) @ cell.linear.weight.T, (96,)).chunk(3, -1)
        u = torch.sigmoid(u - 1)
        assert torch.allclose(cell(x, h), u * torch.tanh(torch.sigmoid(r) * c) + (1 - u) * h, atol=1e-6)


def test_bounded_actor_mean_clips_instead_of_squashing():
    """--actor-mean tanh (DreamerV3): u ~ N(tanh(mu), std), a = clip(u) in the bounds; the greedy action is tanh(mu)."""
    free = setup(macd_mamujoco, actor_mean="free")[0]
    bounded = setup(macd_mamujoco)[0]  # the default
    bounded.actor.load_state_dict(free.actor.state_dict())
    x = torch.randn(64, 2, free.wm.x_dim) * 30  # large inputs: means far outside [-1, 1]
    with torch.no_grad():
        mu = free.actor.dist(x).mean
        assert torch.allclose(bounded.actor.dist(x).mean, torch.tanh(mu))
        assert torch.allclose(bounded.actor.greedy(x), torch.tanh(mu)) and torch.allclose(free.actor.greedy(x),
                                                                                          torch.tanh(mu))
        noise = torch.randn(64, 2, 2)
        a, u, _ = bounded.actor.sample(x, noise)
        assert torch.equal(a, u.clamp(-1, 1)) and not torch.equal(a, torch.tanh(u))


@pytest.mark.parametrize("module", MODULES)
def test_written_out_layers_compute_what_torch_layers_compute(module):
    """per_agent adds the id's weight columns as a per-agent bias: the first layer over [x, one-hot id]; the
    AgentTransformer's written-out layers: nn.TransformerEncoder with the same parameters."""
    torch.manual_seed(0)
    x = torch.randn(5, 2, 3, 6)
    net = module.mlp(6 + 3, 4, 8, 2)
    assert torch.allclose(module.per_agent(net, x), net(torch.cat([x, torch.eye(3).expand(5, 2, 3, 3)], -1)), atol=1e-6)
    tf = module.AgentTransformer(6, 3, 16, 2, 4, 32)
    e = module.per_agent(tf.embed, x).flatten(0, 1)
    assert torch.allclose(tf(x), tf.encoder(e).view(5, 2, 3, 16), atol=1e-5)


@pytest.mark.parametrize("module", MODULES)
def test_latent_products_are_gathers_in_inference_mode(module, monkeypatch):
    """latent_linear: the product of a first layer with [h, z] or [z, a] (z one-hot, zero rows where an episode
    starts) is the plain product, by gathers in inference mode (here from 1 row on) and by the plain product where
    gradients are recorded (z is then a straight-through sample whose gradient reaches every class)."""
    monkeypatch.setattr(module, "GATHER_ROWS", 1)
    torch.manual_seed(0)
    S, C = 3, 4
    z = torch.eye(C)[torch.randint(0, C, (7, 2, S))].flatten(-2)
    z[0] = 0  # an episode start
    w, b = torch.randn(5, 6 + S * C + 2), torch.randn(5)
    x = torch.cat([torch.randn(7, 2, 6), z, torch.randn(7, 2, 2)], -1)  # z with columns before and after it
    with torch.inference_mode():
        assert torch.allclose(module.latent_linear(x, w, b, (6, S, C)), F.linear(x, w, b), atol=1e-5)
        assert torch.allclose(module.latent_linear(x[..., 6:], w[:, 6:], b, (0, S, C)), F.linear(x[..., 6:], w[:, 6:], b),
                              atol=1e-5)
    soft = torch.cat([x[..., :6], torch.rand(7, 2, S * C), x[..., -2:]], -1)  # outside inference mode: any z
    assert torch.equal(module.latent_linear(soft, w, b, (6, S, C)), F.linear(soft, w, b))


class Products(TorchDispatchMode):
    """The (inner, outer) sizes of every matrix product that runs inside it."""

    def __init__(self):
        super().__init__()
        self.sizes = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten.linear.default:  # linear(x, w, b): w is (outer, inner)
            self.sizes.append(tuple(args[1].shape[::-1]))
        elif func in (torch.ops.aten.mm.default, torch.ops.aten.addmm.default, torch.ops.aten.matmul.default):
            self.sizes.append(tuple(args[-1].shape) + (1,) * (args[-1].dim() == 1))  # the right factor: (inner, outer)
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("module", MODULES)
def test_no_rollout_product_reads_the_one_hot_latent(module, monkeypatch):
    """In the counterfactual rollout (and the imagination, which shares its layers) every first layer that reads z
    takes z's part by gathers (here from 1 row on, GATHER_ROWS in a run): no matrix product there has z's S*C
    columns inside its inner size but the one that finds z's classes (S outputs)."""
    monkeypatch.setattr(module, "GATHER_ROWS", 1)
    learner, replay, _ = setup(module)
    wm, S = learner.wm, learner.wm.groups * learner.wm.classes
    d = learner.imagination_batch(replay, np.random.default_rng(0))
    with Products() as seen:
        learner.advantages({k: v[:8] for k, v in d.items()})
    readers = {S, S + wm.comm.embed[0].in_features - S - wm.n_agents, wm.x_dim}  # z; [z, a]; [h, z]
    assert seen.sizes and all(inner not in readers or outer == wm.groups for inner, outer in seen.sizes)
    assert any(inner == S and outer == wm.groups for inner, outer in seen.sizes)


@contextlib.contextmanager
def host_reads():
    """Counts (by calling line) the reads of a tensor's value into Python: item, tolist, bool, float, int, cpu,
    numpy, each a host synchronisation on a GPU. Adam's reads of its step counters, kept on the CPU, are left out."""
    seen, saved = collections.Counter(), {}
    for name in ("item", "tolist", "__bool__", "__float__", "__int__", "cpu", "numpy"):
        saved[name] = getattr(torch.Tensor, name)

        def read(self, *args, _name=name, **kwargs):
            caller = traceback.extract_stack()[-2]
            if f"torch{os.sep}optim" not in caller.filename:
                seen[f"{_name} at {os.path.basename(caller.filename)}:{caller.lineno}"] += 1
            return saved[_name](self, *args, **kwargs)
        setattr(torch.Tensor, name, read)
    try:
        yield seen
    finally:
        for name, method in saved.items():
            setattr(torch.Tensor, name, method)


@pytest.mark.parametrize("module", MODULES)
def test_rollouts_and_model_updates_wait_for_the_device_at_most_twice(module):
    """No host synchronisation in an imagination epoch or in a credit phase of 8 chunks (every rollout step stays on
    the device); two in a world-model update: the finite check of the gradient step and the logged losses, read at
    once."""
    learner, replay, _ = setup(module, model_epochs=1, cf_batch_size=30)
    rng = np.random.default_rng(0)
    with host_reads() as seen:
        d = learner.imagination_batch(replay, rng)
        assert learner.advantages(d)[1] > 0 and math.ceil(len(d["a"]) * 3 / 30) == 8  # 3 branches, 8 chunks
    assert not seen
    with host_reads() as seen:
        learner.train_model(replay, rng)
    assert sum(seen.values()) == 2, seen


@pytest.mark.parametrize("module", MODULES)
def test_counterfactual_q_is_one_plain_rollout_per_branch(module):
    """Eq. 9's batched rollout (all branches at once, random numbers drawn once per start state) against a loop over
    the branches, one rollout each, from the same random numbers: the same Q to float rounding."""
    learner, _, _ = setup(module)
    wm, actor, critic, N, B, hc, gamma = learner.wm, learner.actor, learner.slow_critic, 2, 6, 3, 0.9
    S = wm.groups * wm.classes
    with torch.no_grad():
        for head in (wm.reward_head, critic.head):  # not the zero init: Q of order 1
            torch.nn.init.normal_(head[-1].weight, std=0.3)
        h = torch.randn(B, N, wm.deter_dim)
        z = wm.sample(wm.probs(torch.randn(B, N, S)))
        A = wm.comm.embed[0].in_features - S - N
        a = torch.eye(A)[torch.randint(0, A, (B, N))] if module is macd_smac else torch.rand(B, N, A) * 2 - 1
        first = module.coalition_actions(a, module.macd_coalitions(N)[0], 0.0)  # (B, N + 1, N, A)
    torch.manual_seed(3)
    q = module.counterfactual_q(wm, actor, critic, h, z, first, hc, gamma)
    torch.manual_seed(3)  # the same draws in the same order: per step latents, then the actions' (and availability's)
    draws = []
    for k in range(hc):
        draws.append([torch.rand(B, N, wm.groups)])
        if k + 1 < hc:
            draws[-1] += [torch.rand(B, N, A) for _ in range(2)] if module is macd_smac else [torch.randn(B, N, A)]
    with torch.no_grad():
        for branch in range(N + 1):
            hb, zb, act, ret, disc = h, z, first[:, branch], torch.zeros(B), torch.ones(B)
            for k in range(hc):
                hb, zb = wm.img_step(hb, zb, act, draws[k][0])
                r, c = wm.reward_cont(hb, zb)
                ret, disc = ret + disc * r, disc * gamma * c
                if k + 1 < hc:
                    x = torch.cat([hb, zb], -1)
                    act = (actor.sample(x, wm.avail(hb, zb, draws[k][2]), draws[k][1])[0] if module is macd_smac
                           else actor.sample(x, draws[k][1])[0])
            assert torch.allclose(q[:, branch], ret + disc * critic.value(hb, zb), atol=1e-4)
        assert q.std() > 0.1


@pytest.mark.parametrize("module", [macd_mamujoco, macd_smac])
def test_latent_samples_follow_the_categorical(module):
    """The inverse-CDF sampler draws each group's class with its probability (unimix included): frequencies of
    200k draws within 5 standard errors of p, one group at a time, with uniform numbers shared as the branches
    share them."""
    learner, _, _ = setup(module)
    wm = learner.wm
    torch.manual_seed(0)
    raw = torch.randn(1, 1, wm.groups * wm.classes) * 3  # peaked groups: some classes near the unimix floor
    p = wm.probs(raw)[0, 0]  # (S, C)
    with torch.no_grad():
        z = wm.sample(wm.probs(raw.expand(200_000, 1, -1))).unflatten(-1, (wm.groups, wm.classes))[:, 0]
    assert torch.equal(z.sum(-1), torch.ones(200_000, wm.groups))  # one class per group
    se = (p * (1 - p) / 200_000).sqrt()
    assert ((z.mean(0) - p).abs() <= 5 * se + 1e-6).all()
    u = torch.rand(7, 1, 1, wm.groups)  # one number per start state and group, broadcast over 3 branches
    with torch.no_grad():
        zb = wm.sample(wm.probs(raw.expand(7, 3, 1, -1)), u)
    assert torch.equal(zb[:, 0], zb[:, 1]) and torch.equal(zb[:, 0], zb[:, 2])


# --- what d is and where it enters, which critic and which step Eq. 8 reads, every loss term, the actor's floor ---
@pytest.mark.parametrize("module", MODULES)
def test_eq9_default_action_is_the_zero_vector_in_agent_i_branch_only(module, monkeypatch):
    """Eq. 9 as the learner calls it: branch 0 starts from a_t, branch i+1 from a_t with agent i's action replaced
    by d = the zero vector (Sec. 3.2), every other agent's action unchanged; macd_smac's --default-action noop puts
    the map's stop action there instead."""
    cases = [({}, None)] + ([({"default_action": "noop"}, 1)] if module is macd_smac else [])
    for kw, noop in cases:
        learner, replay, rng = setup(module, **kw)
        if noop is not None:
            learner.default_action = torch.eye(3)[noop]  # DiscreteTargets has no stop action: pretend action 1 is it
        d = learner.imagination_batch(replay, rng)
        seen = []
        q = module.counterfactual_q
        monkeypatch.setattr(module, "counterfactual_q", lambda *a: seen.append(a[5]) or q(*a))
        learner.advantages(d)
        first = torch.cat(seen)  # (B, N + 1, N, A)
        a, N = d["a"], d["a"].shape[1]
        d_vec = torch.zeros(a.shape[-1]) if noop is None else torch.eye(a.shape[-1])[noop]
        assert first.shape[1] == N + 1 and torch.equal(first[:, 0], a)
        for i in range(N):
            assert (first[:, i + 1, i] == d_vec).all(), (i, first[:3, i + 1, i])
            others = [j for j in range(N) if j != i]
            assert torch.equal(first[:, i + 1, others], a[:, others])
        monkeypatch.undo()


@pytest.mark.parametrize("module", MODULES)
@pytest.mark.parametrize("lam", [1.0, 0.5])
def test_eq8_targets_bootstrap_from_the_slow_critic_at_the_next_state(module, lam, monkeypatch):
    """G_t of Eq. 8 by hand from the imagined trajectory: r_{t+1} + gamma c_{t+1} ((1 - lam) V(x_{t+1}) + lam G_{t+1}),
    G_H = V(x_H), with V the slow target critic (not the online one) read at x_{t+1} (not at x_t)."""
    learner, replay, rng = setup(module, gae_lambda=lam, gamma=0.9)
    with torch.no_grad():  # three different critics, each of values that vary with the state
        for net, std in ((learner.critic, 0.5), (learner.slow_critic, 0.3), (learner.wm.reward_head, 0.3)):
            head = net.head if hasattr(net, "head") else net
            torch.nn.init.normal_(head[-1].weight, std=std)
    trajs = []
    imagine = module.imagine
    monkeypatch.setattr(module, "imagine", lambda *a: trajs.append(imagine(*a)) or trajs[-1])
    d = learner.imagination_batch(replay, rng)
    (traj,) = trajs
    H = len(traj["reward"])
    with torch.no_grad():
        slow = learner.slow_critic.value(traj["h"], traj["z"])  # V(x_0) .. V(x_H)
        online = learner.critic.value(traj["h"], traj["z"])
    assert (slow[1:] - slow[:-1]).abs().mean() > 0.05 and (slow - online).abs().mean() > 0.05
    g, targets = slow[H], [None] * H
    for t in reversed(range(H)):
        g = traj["reward"][t] + 0.9 * traj["cont"][t] * ((1 - lam) * slow[t + 1] + lam * g)
        targets[t] = g
    assert torch.allclose(d["target"], torch.stack(targets).flatten(), atol=1e-5)


@pytest.mark.parametrize("module", MODULES)
def test_world_model_loss_has_every_term_of_eq5_with_its_weight(module):
    """Eq. 5: L = L_pred + 0.5 L_dyn + 0.1 L_rep, L_pred the sum of its negative log-likelihoods (state, reward,
    continuation; macd_smac also the available actions) with weight 1; L_dyn = KL[sg(q) || p] and L_rep =
    KL[q || sg(p)] by hand, summed over agents, free bits max(1, KL) per agent (DreamerV3); within one step, L_dyn's
    gradient reaches the prior only, L_rep's the posterior only."""
    learner, replay, rng = setup(module, free_nats=0.0)
    args, wm = learner.args, learner.wm
    assert (args.beta_dyn, args.beta_rep, module.Args().free_nats) == (0.5, 0.1, 1.0)
    batch = replay.sample(rng, 4, 6, "cpu")
    torch.manual_seed(5)
    total, losses = wm.loss(batch, args)
    pred = {"pred_state", "pred_reward", "pred_cont"} | ({"pred_avail"} if module is macd_smac else set())
    assert set(losses) == pred | {"dyn", "rep"}
    torch.manual_seed(5)  # the same latent samples
    _, _, prior, post = wm.observe(batch["obs"], batch["prev_act"], batch["first"])
    kl = (post.exp() * (post - prior)).sum((-2, -1))  # KL[q || p] per (t, b, agent)
    assert kl.min() > 0 and torch.allclose(losses["dyn"], kl.sum(-1).mean(), rtol=1e-5)
    assert torch.allclose(losses["rep"], kl.sum(-1).mean(), rtol=1e-5)
    assert torch.allclose(total, sum(losses[k] for k in pred) + 0.5 * kl.sum(-1).mean() + 0.1 * kl.sum(-1).mean(),
                          rtol=1e-5)
    first_step = {k: v[:1] for k, v in batch.items()}  # no posterior sample feeds a later prior through h
    for term, moved, still in (("dyn", wm.prior_net, wm.post_net), ("rep", wm.post_net, wm.prior_net)):
        wm.zero_grad()
        torch.manual_seed(5)
        wm.loss(first_step, args)[1][term].backward()
        assert moved[-1].weight.grad.abs().sum() > 0, term
        assert still[-1].weight.grad is None or still[-1].weight.grad.abs().sum() == 0, term
    wm.zero_grad()
    torch.manual_seed(5)
    floored = module.Args(**(TINY | dict(free_nats=1e3)))  # every KL under the free bits: the floor, no gradient
    _, losses = wm.loss(batch, floored)
    assert losses["dyn"].item() == losses["rep"].item() == 1e3 * 2  # two agents
    _, losses = wm.loss(batch, module.Args(**(TINY | dict(free_nats=1e3, free_nats_scope="joint"))))
    assert losses["dyn"].item() == losses["rep"].item() == 1e3  # once for the joint latent


def test_continuous_actor_std_stays_within_its_bounds():
    """The actor's std is min_std + (max_std - min_std) sigmoid(raw + 2) (DreamerV3's bounds, 0.1 and 1): at
    raw -> -inf exactly the floor, at +inf the ceiling, at raw = 0 the value in between."""
    learner = setup(macd_mamujoco)[0]
    actor, x = learner.actor, torch.randn(8, 2, learner.wm.x_dim)
    assert (actor.min_std, actor.max_std) == (0.1, 1.0)
    last = actor.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        for raw, std in ((-100.0, 0.1), (100.0, 1.0), (0.0, 0.1 + 0.9 * torch.sigmoid(torch.tensor(2.0)).item())):
            last.bias.fill_(raw)
            assert torch.allclose(actor.dist(x).stddev, torch.full((8, 2, 2), std)), raw


def test_discrete_actor_keeps_its_unimix_floor():
    """macd_smac's actor mixes 1 % of the uniform distribution over the available actions (DreamerV3): however peaked
    its logits, an available action keeps at least 0.01 / (number available), an unavailable one exactly 0."""
    learner = setup(macd_smac)[0]
    actor, x = learner.actor, torch.randn(8, 2, learner.wm.x_dim)
    with torch.no_grad():
        actor.net[-1].weight.zero_()
        actor.net[-1].bias.copy_(torch.tensor([100.0, -100.0, -100.0]))
        avail = torch.ones(8, 2, 3, dtype=torch.bool)
        avail[:, 1, 2] = False
        p = actor.log_probs(x, avail).exp()
    assert torch.allclose(p[:, 0], torch.tensor([0.99 + 0.01 / 3, 0.01 / 3, 0.01 / 3]).expand(8, 3))
    assert torch.allclose(p[:, 1], torch.tensor([0.99 + 0.01 / 2, 0.01 / 2, 0.0]).expand(8, 3))


# --- the credit's signal and noise (credit/signal_agent*, noise_agent*, snr_agent*) ------------------------------
@pytest.mark.parametrize("module", MODULES)
def test_credit_signal_noise_by_hand(module):
    adv = torch.tensor([[1.0, 0.0], [3.0, 0.0]])  # agent 1: no credit in either estimate
    again = torch.tensor([[2.0, 0.0], [1.0, 0.0]])
    signal, noise, snr = module.credit_signal_noise(adv, again)
    # E[A A'] = (2 + 3) / 2 = 2.5; E[(A - A')^2] / 2 = (1 + 4) / 2 / 2 = 1.25
    assert torch.allclose(signal, torch.tensor([2.5 ** 0.5, 0.0]))
    assert torch.allclose(noise, torch.tensor([1.25 ** 0.5, 0.0]))
    assert torch.allclose(snr, torch.tensor([2.0, 0.0]))
    anti = module.credit_signal_noise(adv, -adv)  # estimates that disagree in sign: no signal, all noise
    assert torch.equal(anti[0], torch.zeros(2)) and torch.allclose(anti[1][0], torch.tensor(10.0 ** 0.5))  # (4+36)/4


class RewardIgnoresAgentOne:
    """A world whose one imagined step sets h_i = (first action component of agent i) x u_i, u_i the step's shared
    uniform number, and whose reward is agent 0's h alone: A_0 = a_0 u with u ~ U(0, 1), A_1 = 0. So agent 0's
    signal power is E[a_0^2] / 4 (E[u]^2), its noise power E[a_0^2] / 12 (Var u): SNR 3."""
    groups = 1

    def img_step(self, h, z, a, uniform=None):
        return a[..., :1] * uniform, z

    def reward_cont(self, h, z):
        return h[..., 0, 0], torch.ones(h.shape[:-2])


class ZeroCritic:
    def value(self, h, z):
        return torch.zeros(h.shape[:-2])


@pytest.mark.parametrize("module", MODULES)
def test_credit_noise_tells_a_working_agent_from_one_without_effect(module):
    learner, _, _ = setup(module, cf_horizon=1, credit_noise_states=4000)
    learner.wm, learner.slow_critic = RewardIgnoresAgentOne(), ZeroCritic()
    torch.manual_seed(0)
    B, N = 4000, 2
    a = torch.eye(3)[torch.randint(0, 3, (B, N))] if module is macd_smac else torch.rand(B, N, 2) * 2 - 1
    d = {"h": torch.zeros(B, N, 1), "z": torch.zeros(B, N, 1), "a": a, "avail": torch.ones(B, N, 3, dtype=torch.bool)}
    adv = learner.advantages(d)[0]
    assert torch.equal(adv[:, 1], torch.zeros(B)) and adv[:, 0].abs().mean() > 0.1
    state = torch.get_rng_state()
    logs = learner.credit_noise(d, adv, "test")
    assert torch.equal(torch.get_rng_state(), state)  # the run's own stream is left as it was
    assert logs["credit/snr_agent0"] == pytest.approx(3.0, rel=0.12)
    a0 = (a[:, 0, 0] ** 2).mean().item()
    assert logs["credit/signal_agent0"] == pytest.approx((a0 / 4) ** 0.5, rel=0.05)
    assert logs["credit/noise_agent0"] == pytest.approx((a0 / 12) ** 0.5, rel=0.05)
    assert logs["credit/signal_agent1"] == logs["credit/noise_agent1"] == logs["credit/snr_agent1"] == 0.0
    assert learner.credit_noise(d, adv, "test")["credit/snr_agent0"] != logs["credit/snr_agent0"]  # a new stream


@pytest.mark.parametrize("module", MODULES)
def test_credit_noise_leaves_the_run_as_it_was(module):
    """A policy learning phase with the second estimate and one without it: the same networks afterwards and the
    same random state; only the credit/ figures and their time are added."""
    results = []
    for states in (64, 0):
        learner, replay, rng = setup(module, credit_noise_states=states, imag_epochs=2, ppo_epochs=2)
        logs = learner.train_policy(replay, rng, times := {})
        results.append((learner, logs, times, torch.get_rng_state()))
    (with_, logs, times, state), (without, logs0, times0, state0) = results
    assert "credit/snr_agent1" in logs[0] and "credit/snr_agent1" not in logs0[0] and "credit_noise" in times
    assert "credit_noise" not in times0 and torch.equal(state, state0) and with_.noise_draws == 2
    for part in ("actor", "critic", "slow_critic"):
        for p, q in zip(getattr(with_, part).parameters(), getattr(without, part).parameters()):
            assert torch.equal(p, q), part


# --- the levers of the credit: flags whose defaults leave MACD as it was -----------------------------------------
@pytest.mark.parametrize("module", MODULES)
def test_model_agent_id_recurrent_gives_the_recurrence_the_agent_id(module):
    """--model-agent-id recurrent: agents with equal h get different priors and posteriors, and equal inputs of the
    communication block's output give different GRU steps; by default (comm) equal h gives equal priors."""
    for where in ("comm", "recurrent"):
        wm = setup(module, model_agent_id=where)[0].wm
        h = torch.randn(5, 1, wm.deter_dim).expand(5, 2, -1)  # both agents in the same state
        with torch.no_grad():
            prior = wm.prior(h)
            post = wm.obs_step(h, torch.zeros(5, 2, wm.groups * wm.classes), torch.zeros(5, 2, 2 if module is
                               macd_mamujoco else 3), torch.randn(5, 1, 32).expand(5, 2, -1), torch.zeros(5))[2]
        differ = not torch.allclose(prior[:, 0], prior[:, 1], atol=1e-6)
        assert differ == (where == "recurrent"), where
        assert (wm.gru.input_size if hasattr(wm.gru, "input_size") else None) == 32 + 2 * (where == "recurrent")
        assert wm.prior_net[0].in_features == 32 + 2 * (where == "recurrent")
        if where == "recurrent":
            assert not torch.allclose(post[:, 0], post[:, 1], atol=1e-6)


@pytest.mark.parametrize("module", MODULES)
def test_model_agent_id_action_maps_each_agents_action_by_its_own_trained_matrix(module):
    """--model-agent-id action: M_i a_i enters the communication block; at the identity it is the plain model, with
    M_1 = 0 agent 1's action moves nothing while agent 0's still does, and the model's loss trains each M_i."""
    learner, replay, rng = setup(module, model_agent_id="action")
    wm = learner.wm
    assert setup(module)[0].wm.action_maps is None
    A = wm.action_maps.shape[-1]
    assert wm.action_maps.shape == (2, A, A) and torch.equal(wm.action_maps.detach(), torch.eye(A).repeat(2, 1, 1))
    h, z = torch.randn(5, 2, wm.deter_dim), F.one_hot(torch.randint(0, wm.classes, (5, 2, wm.groups)),
                                                         wm.classes).flatten(-2).float()
    a, b = torch.rand(5, 2, A), torch.rand(5, 2, A)
    with torch.no_grad():
        mapped = wm.recurrent(h, z, a)
        maps, wm.action_maps = wm.action_maps, None
        assert torch.allclose(mapped, wm.recurrent(h, z, a), atol=1e-6)  # identity: the plain model
        wm.action_maps = maps
        wm.action_maps[1] = 0.0
        moved = torch.stack([b[:, 0], a[:, 1]], 1), torch.stack([a[:, 0], b[:, 1]], 1)  # agent 0's, agent 1's moved
        assert not torch.allclose(wm.recurrent(h, z, moved[0]), wm.recurrent(h, z, a), atol=1e-4)
        assert torch.allclose(wm.recurrent(h, z, moved[1]), wm.recurrent(h, z, a), atol=1e-6)
        wm.action_maps.copy_(torch.eye(A).repeat(2, 1, 1))
    wm.zero_grad()
    wm.loss(replay.sample(rng, 4, 6, "cpu"), learner.args)[0].backward()
    assert (wm.action_maps.grad.flatten(1).abs().sum(1) > 0).all()
    assert any(wm.action_maps is p for p in learner.wm_opt.param_groups[0]["params"])
    logs = learner.train_model(replay, rng)
    assert {f"model/action_map_agent{i}" for i in range(2)} <= logs[-1].keys()


@pytest.mark.parametrize("module", MODULES)
def test_action_map_l1_adds_the_sparsity_prior_to_the_model_loss(module):
    """--action-map-l1 lambda: the model's loss gains lambda sum |M| (by hand: the identity's 2A ones, then M = 0.5 I),
    its gradient on M is lambda sign(M) beside the fit's; without --model-agent-id action it is refused."""
    learner, replay, rng = setup(module, model_agent_id="action", action_map_l1=0.25)
    wm, args = learner.wm, learner.args
    A = wm.action_maps.shape[-1]
    batch = replay.sample(rng, 4, 6, "cpu")
    torch.manual_seed(5)
    total, losses = wm.loss(batch, args)
    assert losses["action_map_l1"].item() == pytest.approx(2 * A)
    torch.manual_seed(5)
    plain_total, plain = wm.loss(batch, module.Args(**(TINY | dict(model_agent_id="action"))))
    assert "action_map_l1" not in plain and (total - plain_total).item() == pytest.approx(0.25 * 2 * A, rel=1e-5)
    with torch.no_grad():
        wm.action_maps.mul_(0.5)
    assert wm.loss(batch, args)[1]["action_map_l1"].item() == pytest.approx(A)
    with pytest.raises(ValueError, match="--action-map-l1 penalises the action maps"):
        module.check_args(module.Args(**(TINY | dict(action_map_l1=0.1))))


@pytest.mark.parametrize("module", MODULES)
def test_actor_warmup_trains_the_critic_alone_for_its_phases(module):
    learner, replay, rng = setup(module, actor_warmup=1, actor_lr=1e-2)
    actor, critic = [copy.deepcopy(m.state_dict()) for m in (learner.actor, learner.critic)]
    logs = learner.train_policy(replay, rng, times := {})
    assert all(torch.equal(v, learner.actor.state_dict()[k]) for k, v in actor.items())  # the actor did not move
    assert any(not torch.equal(v, learner.critic.state_dict()[k]) for k, v in critic.items())  # the critic did
    assert "counterfactual" not in times and not any("credit/abs_adv_agent0" in r for r in logs)
    assert all("losses/actor" not in r for r in logs) and any("losses/critic" in r for r in logs)
    learner.train_policy(replay, rng, times := {})  # the second phase: the actor learns from Eq. 9
    assert "counterfactual" in times
    assert any(not torch.equal(v, learner.actor.state_dict()[k]) for k, v in actor.items())
    assert learner.state_dict()["policy_phases"] == 2


@pytest.mark.parametrize("module", MODULES)
def test_cf_critic_chooses_the_critic_that_ends_eq9(module, monkeypatch):
    for which in ("slow", "online"):
        learner, replay, rng = setup(module, cf_critic=which)
        d = learner.imagination_batch(replay, rng)
        seen, q = [], module.counterfactual_q
        monkeypatch.setattr(module, "counterfactual_q", lambda *a: seen.append(a[2]) or q(*a))
        learner.advantages(d)
        assert seen and all(c is (learner.slow_critic if which == "slow" else learner.critic) for c in seen)
        monkeypatch.undo()


def test_authors_actor_std_is_state_independent_and_at_most_one_half():
    learner = setup(macd_mamujoco, actor_std="authors")[0]
    actor, x = learner.actor, torch.randn(64, 2, learner.wm.x_dim) * 10
    with torch.no_grad():
        std = actor.dist(x).stddev
        assert torch.allclose(std, torch.full_like(std, 0.5 * torch.sigmoid(torch.tensor(1.0)).item()))  # 0.366
        actor.theta.fill_(100.0)
        assert actor.dist(x).stddev.max() <= 0.5
    assert actor.net[-1].out_features == 2 and actor.theta.shape == (2, 2)  # the mean only; theta per agent, entry


def test_zero_mean_init_starts_every_state_at_the_centre():
    for init in ("default", "zero"):
        actor = setup(macd_mamujoco, actor_mean_init=init)[0].actor
        x = torch.randn(64, 2, actor.net[0].in_features - 2) * 3
        with torch.no_grad():
            mean, std = actor.dist(x).mean, actor.dist(x).stddev
        assert torch.equal(mean, torch.zeros_like(mean)) == (init == "zero")
        assert std.std() > 1e-3  # the std's output rows keep their random init


@pytest.mark.parametrize("module", MODULES)
def test_step_credit_of_the_video_leaves_the_run_as_it_was(module):
    """The video's credit at one real step: --video-credit-draws estimates of the same state and action, their mean
    and std per agent; the run's random stream is put back, and the same step gives the same numbers."""
    learner = setup(module, video_credit_draws=6)[0]
    wm, N = learner.wm, 2
    h = torch.randn(1, N, wm.deter_dim)
    z = wm.sample(wm.probs(torch.randn(1, N, wm.groups * wm.classes)))
    a = torch.eye(3)[torch.tensor([[0, 2]])] if module is macd_smac else torch.rand(1, N, 2)
    extra = (torch.ones(1, N, 3, dtype=torch.bool),) if module is macd_smac else ()
    with torch.no_grad():
        for head in (wm.reward_head, learner.slow_critic.head):  # not the zero init: credit of order 1
            torch.nn.init.normal_(head[-1].weight, std=0.3)
    state = torch.get_rng_state()
    mean, std = learner.step_credit(h, z, a, 3, *extra)
    assert torch.equal(torch.get_rng_state(), state) and mean.shape == std.shape == (N,) and (std > 0).all()
    again = learner.step_credit(h, z, a, 3, *extra)
    assert torch.equal(mean, again[0]) and not torch.equal(mean, learner.step_credit(h, z, a, 4, *extra)[0])


@pytest.mark.parametrize("module", MODULES)
def test_model_dropout_acts_in_the_communication_block_only_while_the_model_trains(module):
    """--model-dropout p: the communication block drops units (three places a layer, as nn.TransformerEncoderLayer,
    and the attention weights) where gradients are recorded; a rollout (inference mode) computes what p = 0 does,
    and the predictors and the critic never drop."""
    learner, plain = setup(module, model_dropout=0.5)[0], setup(module)[0]  # the same seed: the same weights
    wm = learner.wm
    assert (wm.comm.dropout, wm.trunk.dropout, learner.critic.trunk.dropout, plain.wm.comm.dropout) == (0.5, 0, 0, 0)
    h, z = torch.randn(5, 2, wm.deter_dim), F.one_hot(torch.randint(0, wm.classes, (5, 2, wm.groups)),
                                                         wm.classes).flatten(-2).float()
    a = torch.rand(5, 2, wm.comm.embed[0].in_features - wm.groups * wm.classes - 2)
    with torch.inference_mode():
        assert torch.equal(wm.recurrent(h, z, a), plain.wm.recurrent(h, z, a))
    calls, weights, dropout, sdpa = [], [], F.dropout, F.scaled_dot_product_attention

    def counted(v, p, *rest, **kw):
        calls.append(p)
        return dropout(v, p, *rest, **kw)

    def attention(*qkv, dropout_p=0.0):
        weights.append(dropout_p)
        return sdpa(*qkv, dropout_p=dropout_p)
    F.dropout, F.scaled_dot_product_attention = counted, attention
    try:
        trained = wm.recurrent(h, z, a), wm.recurrent(h, z, a)
    finally:
        F.dropout, F.scaled_dot_product_attention = dropout, sdpa
    layers = 2 * len(wm.comm.encoder.layers)  # two calls
    assert calls == [0.5] * 3 * layers and weights == [0.5] * layers
    assert not torch.allclose(trained[0], trained[1]) and not torch.allclose(trained[0], plain.wm.recurrent(h, z, a))


@pytest.mark.parametrize("module", MODULES)
def test_critic_branch_states_train_the_critic_after_one_agent_played_d(module):
    """--critic-branch-states: a second imagined rollout from the same start states, in which one agent of each plays
    Eq. 9's d at the first step (every other action as sampled), gives the critic, and only the critic, more states;
    the first rollout, which the actor learns from, is the plain one."""
    learner, replay, rng = setup(module, critic_branch_states=True)
    plain, replay_plain, rng_plain = setup(module)
    torch.manual_seed(1)
    d = learner.imagination_batch(replay, rng)
    torch.manual_seed(1)
    d_plain = plain.imagination_batch(replay_plain, rng_plain)
    assert d_plain.keys() == {k for k in d if not k.startswith("branch_")}
    assert all(torch.equal(d[k], d_plain[k]) for k in d_plain)  # drawn before the branch rollout's numbers
    assert {"branch_h", "branch_z", "branch_target", "branch_weight"} <= d.keys()
    assert d["branch_h"].shape == d["h"].shape and not torch.equal(d["branch_h"], d["h"])
    # imagine's default: the masked agents' first actions are d, the others' what the same numbers sample
    h, z, avail = d["h"][:6], d["z"][:6], [d["avail"][:6] > 0] if "avail" in d else []  # SMAC: start avail
    mask = F.one_hot(torch.arange(6) % 2, 2).bool()
    with torch.inference_mode():
        torch.manual_seed(2)
        sampled = module.imagine(learner.wm, learner.actor, h, z, 2, *avail)
        torch.manual_seed(2)
        branch = module.imagine(learner.wm, learner.actor, h, z, 2, *avail, default=(mask, learner.default_action))
    first = branch["a"][0]
    assert torch.equal(first[mask], torch.zeros_like(first[mask]) + torch.as_tensor(learner.default_action))
    assert torch.equal(first[~mask], sampled["a"][0][~mask]) and not torch.equal(branch["h"][1], sampled["h"][1])
    # the critic's loss is the mean over both rollouts' states: a copy of the first changes nothing, other targets do
    mb, adv = torch.arange(len(d["a"])), torch.zeros_like(d["logp"])
    copies = {f"branch_{k}": d[k] for k in ("h", "z", "target", "weight")}
    after = []
    for extra in ({}, copies, copies | {"branch_target": d["target"] + 5}):
        critic = copy.deepcopy(learner.critic.state_dict()), copy.deepcopy(learner.critic_opt.state_dict())
        learner.ppo_update(d_plain | extra, adv, mb)
        after.append([p.detach().clone() for p in learner.critic.parameters()])
        learner.critic.load_state_dict(critic[0]), learner.critic_opt.load_state_dict(critic[1])
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(after[0], after[1]))
    assert not all(torch.allclose(a, b, atol=1e-6) for a, b in zip(after[0], after[2]))
