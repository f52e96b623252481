import functools
import glob
import inspect
import json
import math
import os
import signal
import subprocess
import sys
import time
import types

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import macd_mamujoco  # noqa: E402
import macd_smac  # noqa: E402
from envs import smac as smac_envs  # noqa: E402
from macd_smac import (  # noqa: E402
    Args, Learner, coalition_actions, coma_actions, coma_alternatives, counterfactual_q, credit_advantage, imagine,
    macd_coalitions, policy_step, shapley_coalitions,
)
from test_macd_mamujoco import assert_launches_recorded  # noqa: E402
from test_progress import sigterm_when_shown  # noqa: E402

TINY = dict(hidden_dim=32, deter_dim=32, stoch_groups=4, stoch_classes=4, heads=2, ff_dim=64, twohot_bins=41)
TINY_FLAGS = ["--map-name", "3m", "--total-timesteps", "200", "--learning-starts", "60", "--model-epochs", "2",
              "--model-batch-size", "4", "--seq-len", "8", "--imag-epochs", "1", "--imag-batch-size", "2",
              "--imag-horizon", "4", "--ppo-epochs", "2", "--ppo-minibatch-size", "16", "--hidden-dim", "32",
              "--deter-dim", "32", "--stoch-groups", "4", "--stoch-classes", "4", "--heads", "2", "--ff-dim", "64",
              "--cf-horizon", "2", "--eval-interval", "100", "--eval-episodes", "2", "--win-rate-window", "4"]
SMAX_PAPER_MAPS = ["2s3z", "3s_vs_4z", "3s5z", "3s_vs_5z", "5m_vs_6m"]  # Table 1 minus MMM (no medivac in SMAX)


@pytest.fixture(scope="module")
def env_3m():
    return smac_envs.make_env("3m", "smax", seed=0)


# --- the shared parts of the two scripts compute the same ----------------------------------------------------------
@pytest.mark.parametrize("module", [macd_mamujoco, macd_smac])
def test_shared_math_in_both_scripts(module):
    th = module.TwoHot(5, 2.0)
    assert torch.allclose(th.encode(torch.tensor(math.expm1(0.25))), torch.tensor([0.0, 0.0, 0.75, 0.25, 0.0]))
    g = module.lambda_return(torch.tensor([1.0, 2.0]), torch.tensor([0.5, 0.5]), torch.tensor([4.0, 8.0]), 1.0)
    assert torch.allclose(g, torch.tensor([1 + 0.5 * 2 + 0.25 * 8, 2 + 0.5 * 8]))
    loss, _ = module.ppo_actor_loss(torch.log(torch.tensor([[1.5, 0.5]])), torch.zeros(1, 2),
                                    torch.tensor([[1.0, -2.0]]), 0.2)
    assert loss.item() == pytest.approx(-(1.2 - 1.6))


SHARED = ["symlog", "symexp", "TwoHot", "categorical_kl", "kl_losses", "lambda_return", "imagination_weights",
          "mlp", "per_agent", "latent_linear", "LayerNormGRUCell", "normalize_advantages", "AgentTransformer", "Critic",
          "credit_advantage", "coalition_actions", "macd_coalitions", "shapley_coalitions", "coma_actions",
          "ppo_actor_loss", "critic_loss", "state_error", "write_state_error", "timed", "mean_logs",
          "credit_signal_noise", "credit_panel", "overlay_credit", "rng_states", "set_rng_states",
          "Replay.add", "Replay.sample", "Replay.mark", "Replay.state_dict", "Replay.load_state_dict",
          "save_checkpoint", "load_checkpoint", "saved_args", "code_version", "write_json", "Learner.state_dict",
          "Learner.load_state_dict", "Learner.step", "Learner.rollout_precision", "Learner.train_model",
          "Learner.credit_noise", "Learner.advantages_apart", "Learner.train_policy"]


@pytest.mark.parametrize("name", SHARED)
def test_shared_parts_are_identical_to_the_letter(name):
    part = lambda module: functools.reduce(getattr, name.split("."), module)  # "Learner.step": a method
    assert inspect.getsource(part(macd_mamujoco)) == inspect.getsource(part(macd_smac))


# --- the environment wrapper -------------------------------------------------------------------------------------
@pytest.mark.parametrize("map_name", SMAX_PAPER_MAPS)
def test_sampled_actions_are_always_available_dead_agents_included(map_name):
    """Random-policy battles on every SMAX map of Table 1: the actor (masked by the real available actions) never
    picks an unavailable action, also for dead agents, whose only available action is stop."""
    env = smac_envs.make_env(map_name, "smax", seed=0)
    torch.manual_seed(0)
    learner = Learner(Args(**TINY), env, torch.device("cpu"))
    obs, _, avail = env.reset()
    h, z = learner.wm.initial(1, "cpu")
    prev, first, dead_steps = np.zeros((env.n_agents, env.act_dim), np.float32), 1.0, 0
    for _ in range(300):
        h, z, action = policy_step(learner.wm, learner.actor, h, z, obs, prev, first, avail)
        assert action.sum(-1).tolist() == [1.0] * env.n_agents
        assert (avail[np.arange(env.n_agents), action.argmax(-1)] == 1).all()
        dead_steps += int((avail.sum(-1) == 1).sum())
        obs, _, avail, _, terminated, truncated, _ = env.step(action.argmax(-1))
        prev, first = action, 0.0
        if terminated or truncated:
            obs, _, avail = env.reset()
            h, z, prev, first = *learner.wm.initial(1, "cpu"), np.zeros_like(prev), 1.0
    assert dead_steps > 0  # the check covered dead agents


def test_smax_wrapper_shapes_and_episode_end(env_3m):
    obs, state, avail = env_3m.reset()
    assert obs.shape == (3, env_3m.obs_dim) and state.shape == (env_3m.state_dim,) and avail.shape == (3, 8)
    assert env_3m.noop_action == 4 and avail[:, 4].all()
    assert env_3m.first_attack == 5 and avail[:, :5].all() and not avail[:, 5:].any()  # the enemy starts out of range
    attacks_seen = []

    def stand_still():
        env_3m.reset()
        for t in range(1, 101):
            _, _, avail, _, terminated, truncated, won = env_3m.step(np.full(3, env_3m.noop_action))
            attacks_seen.append(avail[:, 5:].any())
            if terminated or truncated:
                return t, terminated, truncated, won

    # standing still, the allies are shot dead by the heuristic enemy: a lost battle ends the episode
    t, terminated, truncated, won = stand_still()
    assert t < env_3m.max_steps and (terminated, truncated, won) == (True, False, False)
    assert any(attacks_seen)  # the attacking enemy came into range
    limit, env_3m.max_steps = env_3m.max_steps, 5  # a time limit before that is a truncation, not a termination
    try:
        assert stand_still() == (5, False, True, False)
    finally:
        env_3m.max_steps = limit


def test_smax_wrapper_is_deterministic_under_a_seed():
    def rollout(seed):
        env, rng, out = smac_envs.make_env("3m", "smax", seed=seed), np.random.default_rng(0), []
        obs, _, avail = env.reset()
        for _ in range(40):
            obs, _, avail, reward, terminated, truncated, _ = env.step([rng.choice(np.flatnonzero(r)) for r in avail])
            out.append(np.concatenate([obs.ravel(), [reward]]))
            if terminated or truncated:
                obs, _, avail = env.reset()
        return np.stack(out)

    first = rollout(3)
    assert np.array_equal(first, rollout(3))
    assert not np.array_equal(first, rollout(4))


def test_real_starcraft2_backend():
    try:
        smac_envs.check_env_args("3m", "sc2")
    except ValueError as e:
        pytest.skip(f"StarCraft II is absent: {e}")
    env = smac_envs.make_env("3m", "sc2", seed=0)
    obs, state, avail = env.reset()
    obs, state, avail, reward, terminated, truncated, won = env.step(np.flatnonzero(avail[0])[:1].repeat(env.n_agents))
    assert obs.shape == (env.n_agents, env.obs_dim) and avail.shape == (env.n_agents, env.act_dim)
    env.close()


@pytest.mark.parametrize("map_name,backend,message", [
    ("MMM", "smax", "MMM needs a medivac, which SMAX lacks; use --backend sc2"),
    ("4s4z", "smax", "unknown --map-name '4s4z' for smax; choose from"),
])
def test_bad_maps_are_one_line_errors(map_name, backend, message):
    with pytest.raises(ValueError, match=message):
        smac_envs.check_env_args(map_name, backend)


def test_sc2_backend_maps_starcraft_env(monkeypatch, tmp_path):
    """oxwhirl's StarCraft2Env (faked: StarCraft II cannot be installed here) behind the same interface."""

    class FakeSC2:
        def __init__(self, map_name, difficulty, seed):
            assert difficulty == "7"
            self.t = 0

        def get_env_info(self):
            return {"n_agents": 2, "n_actions": 7, "obs_shape": 5, "state_shape": 9, "episode_limit": 3}

        def reset(self):
            self.t = 0

        def get_obs(self):
            return [np.zeros(5)] * 2

        def get_state(self):
            return np.zeros(9)

        def get_avail_actions(self):
            return [[1, 1, 0, 0, 0, 0, 0]] * 2

        def step(self, actions):
            self.t += 1
            return 0.5, self.t == 3, {"episode_limit": self.t == 3, "battle_won": False}

        def close(self):
            pass

    fake = types.ModuleType("smac.env")
    fake.StarCraft2Env = FakeSC2
    monkeypatch.setitem(sys.modules, "smac", types.ModuleType("smac"))
    monkeypatch.setitem(sys.modules, "smac.env", fake)
    monkeypatch.setenv("SC2PATH", str(tmp_path))
    env = smac_envs.make_env("MMM", "sc2", seed=0)
    obs, state, avail = env.reset()
    assert (env.n_agents, env.act_dim, obs.shape, avail.shape) == (2, 7, (2, 5), (2, 7))
    assert env.step(np.zeros(2))[3:] == (0.5, False, False, False)
    env.step(np.zeros(2))
    assert env.step(np.zeros(2))[3:] == (0.5, False, True, False)  # the time limit is a truncation


def test_sc2_backend_missing_is_a_one_line_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "smac.env", None)  # import fails
    with pytest.raises(ValueError, match="needs oxwhirl's SMAC"):
        smac_envs.check_env_args("MMM", "sc2")


# --- the categorical actor and the available-action predictor ------------------------------------------------------
def test_masked_categorical_actor_with_unimix(env_3m):
    learner = Learner(Args(**TINY), env_3m, torch.device("cpu"))
    x = torch.randn(4, 3, learner.wm.x_dim)
    avail = torch.zeros(4, 3, 8, dtype=torch.bool)
    avail[..., [1, 4, 6]] = True
    avail[:, 2] = False
    avail[:, 2, 4] = True  # agent 2 is dead: stop only
    logp = learner.actor.log_probs(x, avail)
    assert torch.isinf(logp[~avail]).all() and torch.allclose(logp.exp().sum(-1), torch.ones(4, 3))
    assert (logp[avail].exp() >= 0.01 / 3 - 1e-7).all()  # 1% unimix over the available actions
    assert torch.equal(logp[:, 2, 4], torch.zeros(4))
    a, _, lp = learner.actor.sample(x, avail)
    logp2, entropy = learner.actor.log_prob_entropy(x, a, avail)
    assert torch.allclose(lp, logp2) and torch.isfinite(entropy).all()
    assert torch.allclose(entropy[:, 2], torch.zeros(4))
    (logp2.sum() + entropy.sum()).backward()  # masked actions must not turn gradients into NaN (log 0)
    assert all(torch.isfinite(p.grad).all() for p in learner.actor.parameters())


def test_predicted_unavailable_actions_are_never_imagined(env_3m):
    torch.manual_seed(0)
    args = Args(**TINY)
    learner = Learner(args, env_3m, torch.device("cpu"))
    with torch.no_grad():  # the predictor says: actions 0, 1 and 5 are never available
        last = learner.wm.avail_head[-1]
        last.weight.zero_()
        last.bias.fill_(30.0)
        last.bias[[0, 1, 5]] = -30.0  # probability 1e-13: sampled, never available
    h = torch.randn(64, 3, args.deter_dim)
    z = learner.wm.sample(learner.wm.probs(torch.randn(64, 3, 16)))
    start = torch.ones(64, 3, 8, dtype=torch.bool)
    start[..., [0, 1, 5]] = False  # the real mask at the start states says the same
    traj = imagine(learner.wm, learner.actor, h, z, 6, start)
    picked = traj["a"].argmax(-1)
    assert not torch.isin(picked, torch.tensor([0, 1, 5])).any()
    assert len(picked.unique()) >= 4  # the rest are sampled
    seen = []  # the counterfactual rollout masks its actions in the same way
    sample = learner.actor.sample

    def spy(x, avail, uniform=None):
        out = sample(x, avail, uniform)
        seen.append(out[0].argmax(-1))
        return out

    learner.actor.sample = spy
    first = coalition_actions(traj["a"][0], macd_coalitions(3)[0], 0.0)
    counterfactual_q(learner.wm, learner.actor, learner.critic, h, z, first, 4, 0.99)
    assert len(seen) == 3 and not torch.isin(torch.cat(seen), torch.tensor([0, 1, 5])).any()
    # MACD-COMA's alternatives a'_i: the unavailable ones carry no weight and are replaced by the agent's own action
    avail = learner.wm.avail(h, z)
    alternatives, weight = coma_alternatives(learner.actor, torch.cat([h, z], -1), traj["a"][0], avail)
    assert torch.equal(weight[..., [0, 1, 5]], torch.zeros(64, 3, 3))
    assert torch.allclose(weight.sum(-1), torch.ones(64, 3))
    first = coma_actions(traj["a"][0], alternatives)[0]
    assert not torch.isin(first.argmax(-1), torch.tensor([0, 1, 5])).any()


# --- Eq. 9 with one-hot actions on a hand-built model ------------------------------------------------------------
class HandWorld:
    """h_{i,t} is agent i's last one-hot action; the reward after each transition is 1 if agent 0's action was 2.
    Every action is always available. Agent 1's action changes nothing."""
    groups, classes = 1, 2

    def img_step(self, h, z, a, uniform=None):
        return a.clone(), z

    def reward_cont(self, h, z):
        return h[..., 0, 2], torch.ones(h.shape[:-2])

    def avail(self, h, z, uniform=None):
        return torch.ones_like(h, dtype=torch.bool)


class HandActor:
    """Every agent always takes action 0."""

    def sample(self, x, avail, uniform=None):
        a = torch.zeros(*x.shape[:-1], 4)
        a[..., 0] = 1
        return a, a, torch.zeros(x.shape[:-1])


class HandCritic:
    def value(self, h, z):
        return torch.full(h.shape[:-2], 5.0)


@pytest.mark.parametrize("default,expected", [(0.0, [1.0, 0.0]), (torch.eye(4)[2], [0.0, 0.0])])
def test_discrete_counterfactual_advantage_on_hand_built_model(default, expected):
    a = torch.eye(4)[torch.tensor([[2, 3]])]  # one start state: agent 0 takes action 2, agent 1 action 3
    h = torch.zeros(1, 2, 4)
    masks, plus, minus, weight = macd_coalitions(2)
    q = counterfactual_q(HandWorld(), HandActor(), HandCritic(), h, h, coalition_actions(a, masks, default), 3, 0.9)
    # factual: r_1 = 1, then r = 0 (the policy takes action 0), then 0.9^3 V = 0.729 * 5
    assert q[0, 0].item() == pytest.approx(1 + 0.729 * 5)
    # d = zero vector: agent 0 loses its reward of 1; d = one-hot of action 2 (as if 2 were the no-op): nothing lost
    assert torch.allclose(credit_advantage(q, plus, minus, weight), torch.tensor([expected]))


class TableWorld:
    """h = the joint one-hot action; reward = sum_i TABLE[i] . h_i (0 for d = the zero vector); H_c = 1, V = 0."""
    groups, classes = 1, 2
    TABLE = torch.tensor([[1.0, -2.0, 0.5, 3.0], [0.0, 4.0, -1.0, 2.0], [0.0, 0.0, 0.0, 0.0]])  # agent 2: no effect

    def img_step(self, h, z, a, uniform=None):
        return a.clone(), z

    def reward_cont(self, h, z):
        return (h * self.TABLE).sum((-2, -1)), torch.ones(h.shape[:-2])


class TableActor:
    """pi_i over the available actions, proportional to PREF."""
    PREF = torch.tensor([1.0, 2.0, 3.0, 4.0])

    def log_probs(self, x, avail):
        p = self.PREF * avail
        return torch.log(p / p.sum(-1, keepdim=True))


@pytest.mark.parametrize("rule", ["macd", "coma", "shapley"])
def test_discrete_additive_reward_for_every_rule(rule):
    a = torch.eye(4)[torch.tensor([[3, 1, 2], [0, 2, 1]])]  # (B=2, N=3, A=4)
    avail = torch.ones(2, 3, 4, dtype=torch.bool)
    avail[1, 0, 3] = False  # start state 1: agent 0 cannot take action 3
    table = TableWorld.TABLE
    own = (a * table).sum(-1)
    if rule == "coma":  # f_i(a_i) - sum_j pi_i(j) f_i(j), pi over the available actions
        pi = TableActor.PREF * avail / (TableActor.PREF * avail).sum(-1, keepdim=True)
        expected = own - (pi * table).sum(-1)
        alternatives, weight = coma_alternatives(TableActor(), torch.zeros(2, 3, 1), a, avail)
        first, plus, minus = coma_actions(a, alternatives)
    else:  # f_i(a_i) - f_i(d), d = the zero vector
        expected = own
        masks, plus, minus, weight = macd_coalitions(3) if rule == "macd" else shapley_coalitions(3, 6, 0)
        first = coalition_actions(a, masks, 0.0)
    h = torch.zeros(2, 3, 4)
    q = counterfactual_q(TableWorld(), None, HandCritic(), h, h, first, 1, 0.9) - 5.0  # HandCritic: V = 5
    adv = credit_advantage(q, plus, minus, weight)
    assert torch.allclose(adv, expected, atol=1e-6)
    assert torch.equal(adv[:, 2], torch.zeros(2))


# --- the script as a user runs it --------------------------------------------------------------------------------
def run_script(tmp_path, *flags):
    return subprocess.run([sys.executable, os.path.join(ROOT, "macd_smac.py"), "--runs-dir", str(tmp_path / "runs"),
                           *flags], capture_output=True, text=True, cwd=ROOT, timeout=900)


@pytest.mark.parametrize("extra", [[], ["--default-action", "noop", "--cf-horizon", "0", "--train-every", "100",
                                        "--reward-scale", "1"]])
def test_smoke_run_writes_win_rates(tmp_path, extra):
    out = run_script(tmp_path, *TINY_FLAGS, *extra, "--save-model")
    assert out.returncode == 0, out.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    episodes = [r for r in rows if "charts/episodic_return" in r]
    assert episodes and all(0.0 <= r["charts/win_rate"] <= 1.0 and r["charts/battle_won"] in (0.0, 1.0) for r in episodes)
    updates = [r for r in rows if "losses/model_pred_avail" in r]
    assert updates and all(math.isfinite(r["losses/actor"]) for r in updates)
    # learning phases: after every battle from --learning-starts 60 on, or at the first battle end after each
    # multiple of --train-every (never after the last step)
    every, learned, last = (100 if "--train-every" in extra else 0), [], 0
    for step in (r["global_step"] for r in episodes if 60 <= r["global_step"] < 200):
        if not every or step // every > last // every:
            learned, last = learned + [step], step
    assert [r["global_step"] for r in updates] == learned
    assert not every or len(learned) < sum(60 <= r["global_step"] < 200 for r in episodes)
    evals = [r for r in rows if "eval/win_rate" in r]
    # at the first battle end after step 100, and at step 200, the end of the run (inside a battle, or at its end)
    assert [r["global_step"] for r in evals][1:] == [200] and 100 <= evals[0]["global_step"] < 200
    assert all(0 <= r["eval/win_rate"] <= 1 for r in evals)
    # sampled actions (Table 1's measure) and greedy ones beside them
    assert all(0 <= r["eval/greedy_win_rate"] <= 1 and 1 <= r["eval/greedy_episodic_length"] <= 100 for r in evals)
    assert all(1 <= r["eval/episodic_length"] <= 100 for r in evals)  # a battle: one step at least, SMAX's cap 100
    # the replay learns from --reward-scale x the environment's reward; the logged returns stay the environment's
    replay = torch.load(run_dir / "checkpoint.pt", weights_only=True)["replay"]
    starts = np.flatnonzero(replay["first"].numpy())
    # complete battles between reset rows; the oldest is dropped, its start may have been overwritten (the buffer
    # holds --total-timesteps rows, and every battle adds a reset row)
    stored = [replay["reward"][a + 1:b].sum().item() for a, b in zip(starts, starts[1:])][1:]
    scale = 1.0 if "--reward-scale" in extra else 10.0  # default on smax: 10
    logged = [scale * r["charts/episodic_return"] for r in episodes]
    assert len(stored) >= 2 and any(stored == pytest.approx(logged[i:i + len(stored)], rel=1e-5, abs=1e-6)
                                    for i in range(len(logged)))
    # benchmarks/smac_diagnose.py reads the same replay: its stored-reward figures are the buffer's own
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    from smac_diagnose import diagnose

    found, n = diagnose(str(run_dir)), len(replay["reward"]) // 8 * 8  # whole chunks of --seq-len 8
    assert found["steps"] == n and found["stored_reward_std"] == pytest.approx(replay["reward"][:n].std(False).item())
    avail = replay["avail"][:n] > 0
    can_attack = avail[..., 5:].any(-1)
    assert found["attack_available"] == pytest.approx(can_attack.float().mean().item())
    uniform = (avail[..., 5:].sum(-1) / avail.sum(-1))[can_attack].mean().item()
    assert found["attack_prob_uniform"] == pytest.approx(uniform)
    assert 0 <= found["greedy_attacks"] <= 1 and 0 < found["attack_prob"] < 1 and -1 <= found["reward_corr"] <= 1
    batched = diagnose(str(run_dir), chunks_per_batch=3)  # 25 chunks in batches of 3 cover the same steps
    for key in ("steps", "stored_reward_std", "attack_available", "attack_prob_uniform"):
        assert batched[key] == pytest.approx(found[key])


@pytest.mark.parametrize("extra", [["--credit", "rmco", "--state-error-episodes", "2", "--state-error-horizon", "8"],
                                   ["--credit", "coma", "--world-model", "dide"], ["--credit", "shapley"]])
def test_smoke_run_of_each_ablation(tmp_path, extra):
    out = run_script(tmp_path, *TINY_FLAGS, *extra)
    assert out.returncode == 0, out.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    updates = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if "losses/model" in line]
    assert updates and all(math.isfinite(r["losses/actor"]) for r in updates)
    per_start = {"rmco": 0, "coma": 1 + 3 * 8, "shapley": 8}[extra[1]]  # 3m: 3 agents, 8 actions
    assert all(r["credit/branch_rollouts"] == 2 * 64 * per_start for r in updates)
    assert all(("losses/model_pred_obs" in r) == ("dide" in extra) for r in updates)
    assert (run_dir / "state_error.csv").exists() == ("--state-error-episodes" in extra)


@pytest.mark.parametrize("flags,message", [
    (["--map-name", "MMM"], "MMM needs a medivac"),
    (["--cf-horizon", "-2"], "--cf-horizon must be >= 0"),
    (["--map-name", "3m", "--backend", "sc2"], "the sc2 backend needs"),
    (["--default-action", "first"], "--default-action"),
    (["--world-model", "dide", "--state-error-episodes", "4"], "which SMAC maps lack"),
    (["--backend", "targets", "--map-name", "4x5", "--default-action", "noop"], "the targets backend has no no-op"),
    (["--backend", "targets", "--map-name", "4x5", "--capture-video"], "--capture-video draws SMAX battles only"),
    (["--backend", "targets", "--map-name", "five"], "--map-name 'five' is not NxA"),
])
def test_bad_input_is_one_line_and_leaves_no_run_dir(tmp_path, flags, message):
    out = run_script(tmp_path, *flags)
    assert out.returncode != 0 and message in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "runs").exists()


# --- reproducible, resumable runs; video -----------------------------------------------------------------------------
def metrics(run_dir):
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if not k.startswith("time/") and k != "charts/SPS"} for r in rows]


def test_sigterm_mid_iteration_then_resume_reproduces_the_run_then_eval_video(tmp_path):
    """A run stopped by SIGTERM during a training iteration (40 model updates) stops before the next update with
    the checkpoint of the battle end before it; resumed, it redoes that iteration and its metrics are those of an
    uninterrupted run of the same seed (JAX keys, torch, numpy and the win-rate window all restored). Then
    --eval-only records a gif, with the agents' credit beside each frame."""
    flags = [*TINY_FLAGS, "--total-timesteps", "130", "--model-epochs", "40", "--save-model"]
    assert run_script(tmp_path / "a", *flags).returncode == 0
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "macd_smac.py"), "--runs-dir",
                             str(tmp_path / "b" / "runs"), *flags], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    _, err = sigterm_when_shown(proc)
    assert proc.returncode == 143, err[-2000:]
    (a,), (b,) = ((tmp_path / n / "runs").iterdir() for n in ("a", "b"))
    assert torch.load(b / "checkpoint.pt", weights_only=True)["episode_end_work"]
    assert len(metrics(b)) < len(metrics(a)) and metrics(b) == metrics(a)[:len(metrics(b))]
    script = [sys.executable, os.path.join(ROOT, "macd_smac.py"), "--resume", str(b)]
    out = subprocess.run(script, capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    assert metrics(b) == metrics(a)
    assert_launches_recorded(b, 2)
    out = subprocess.run(script + ["--eval-only", "--eval-episodes", "1", "--capture-video"], capture_output=True,
                         text=True, cwd=ROOT, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    video, table = sorted((b / "videos").iterdir())  # the gif and its credit's numbers
    from PIL import Image

    steps = json.loads((b / "eval_only.jsonl").read_text())
    with Image.open(video) as gif:
        assert video.suffix == ".gif" and gif.n_frames >= 2
        frames = gif.n_frames
    credit = np.loadtxt(table, delimiter=",", skiprows=1, ndmin=2)  # step, agent, credit, noise
    assert table.name == video.name + ".credit.csv" and np.isfinite(credit).all()
    assert credit.shape == ((frames - 1) * 3, 4) and set(credit[:, 1]) == {0, 1, 2}  # 3m: a row per step and agent
    # the run ended inside a battle: the checkpoint, and so the evaluation, is from the last battle end
    assert steps["global_step"] == max(r["global_step"] for r in metrics(a) if "charts/episodic_return" in r)
