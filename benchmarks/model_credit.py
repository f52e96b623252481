"""Does the world model know which agents count? Eq. 9's model part, measured offline against the known answer of
the continuous known-answer task (envs/targets.py), where agent i's true credit is its own reward term and a lazy
agent's is exactly 0:

    python benchmarks/model_credit.py --updates 0 500 1000 2000 [flags of macd_mamujoco.py, e.g. --free-nats 0.1]
    python benchmarks/model_credit.py --run runs/<run_name> --updates 0 1000   # a run's model, on its own replay
    python benchmarks/model_credit.py --updates 1000 --common-actions 0.25   # random actions that move together
    python benchmarks/model_credit.py --updates 1000 --episode-actions 0.45  # ... with a part held all episode

The network sizes and the model's optimiser are the continuous known-answer grid's (results/known_answer/targets.yaml,
its `extra:` line; flags given here come after it and win), on Targets 4x2+2 unless --agent-conf says otherwise. A
replay of --data-steps steps of uniformly random actions is filled once; then the world model alone is trained, and
after each number of --updates it is measured on the posterior states of 64 fixed replayed sequences, each with a
fresh uniformly random joint action a and the branches of Eq. 9 ({d, a_-i} for every agent i):
- reward credit: r'(a) - r'({d, a_-i}) of the first imagined step (mean over --draws latent draws, common random
  numbers as in the script), its mean |.| for the working and the lazy agents, their ratio (the truth: 0) and its
  correlation with the true difference of the working agents' rewards (the truth: 1); `H_c` the same over
  --cf-horizon steps of the actor (untrained; with --run, the run's), rewards only (no critic, so no bootstrap);
- latent change: how far agent i's default action moves the prior p(z | h) of its own latent and of the other
  agents' (total variation summed over the latent groups, mean over agents): a lazy agent's should be 0.
With --run, the world model and the replay are a Targets run's (its checkpoint, written with --save-model): what the
model had learned when the run stopped, on the data of the run's own policy, and after more updates on that data;
and Eq. 9 itself as the run computes it (its actor's imagined states and actions, its critic), in full, with the
rewards alone (the bootstrap left out), and with each agent's own latent put back to branch 0's before V reads it
(what remains of the bootstrap comes through the other agents' latents): the lazy agents' mean |A| over the
working agents'; and how the run's own actions confound the agents: the mean correlation of a lazy agent's action
with a working agent's (same entry, same step) in each fifth of the replay, oldest first (0 for independent
actions; the model cannot tell apart agents whose actions move together), and the share of each agent's action
variance that lies between episodes (a policy's response to what does not change within an episode).
"""
import os
import sys
from dataclasses import dataclass, field, fields

import numpy as np
import torch
import tyro
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import macd_mamujoco as macd  # noqa: E402
from envs.targets import STEP  # noqa: E402
from time_iteration import fill_replay  # noqa: E402


@dataclass
class Probe:
    updates: list[int] = field(default_factory=lambda: [0, 500, 1000, 2000])
    """world-model updates after which to measure (ascending)"""
    data_steps: int = 2500
    """env steps of uniformly random actions in the replay (the grid's budget)"""
    draws: int = 8
    """latent draws averaged per measurement"""
    run: str | None = None
    """a Targets run directory with a checkpoint: its model and replay instead of fresh ones (then --data-steps and
    the script's flags are not used)"""
    fresh: bool = False
    """with --run: a newly initialised model on the run's replay (what that data teaches, apart from the run's path;
    the Eq. 9 lines, which describe the run's own networks, are left out)"""
    skip_oldest: int = 0
    """with --run: leave out the replay's oldest steps (the first episodes' actions, correlated across agents)"""
    common_actions: float = 0.0
    """without --run: every agent's random action is sqrt(c) u + sqrt(1 - c) u_i (clipped to the box), u one uniform
    draw per step that all agents share, so that any two agents' actions correlate by about c, as a shared policy's
    do (the correlation of a lazy agent's with a working agent's is printed)"""
    action_floor: float = 0.0
    """without --run: every random action entry has a magnitude uniform in [f, 1] (a random sign), so that the data
    hold no action near Eq. 9's default action 0, as a run's replay (its policies' actions sit near the box's edges)"""
    episode_actions: float = 0.0
    """without --run: every agent's random action is sqrt(e) m_i + sqrt(1 - e) u_i (clipped), m_i a draw of its own
    held for the whole episode, so that a share of about e of its variance lies between episodes, as a policy's
    does whose agent sees the same observation all episode (a lazy agent's; the shares are printed)"""


class ZeroCritic:
    """V = 0: Q of Eq. 9 without its bootstrap, the imagined rewards alone."""

    def value(self, h, z):
        return torch.zeros(h.shape[:-2], device=h.device)


class OwnLatentPutBack:
    """The critic V, with branch i+1's agent i given branch 0's latent (h_i, z_i) before it is read: Eq. 9's
    bootstrap without what agent i's default action did to agent i's own latent, the other agents' left as they
    are. h, z: (B, K = N + 1, N, .), branch 0 first (the branches of Eq. 9)."""

    def __init__(self, critic):
        self.critic = critic

    def value(self, h, z):
        agents = torch.arange(h.shape[-2], device=h.device)
        h, z = h.clone(), z.clone()
        h[:, agents + 1, agents], z[:, agents + 1, agents] = h[:, 0, agents], z[:, 0, agents]
        return self.critic.value(h, z)


def lazy_over_working(x, active: int) -> float:
    """Mean of x (N,) over the lazy agents (the last N - active) over its mean over the working ones."""
    return (x[active:].mean() / x[:active].mean()).item() if len(x) > active else float("nan")


def action_correlation(act, first, active: int, parts: int = 5) -> list[float]:
    """The mean correlation of a lazy agent's action with a working agent's (same entry, same step) in each of
    `parts` consecutive parts of a replay's actions act (T, N, A), leaving out the steps that start an episode
    (first = 1: no previous action)."""
    out = []
    for part in np.array_split(np.arange(len(act)), parts):
        x = act[part][first[part] == 0]
        c = np.corrcoef(x.reshape(len(x), -1).T).reshape(*act.shape[1:], *act.shape[1:])  # (N, A, N, A)
        out.append(float(np.nanmean(np.einsum("iaja->ija", c)[active:, :active])))
    return out


def episode_share(act, first, active: int) -> tuple[float, float]:
    """The share of the actions' variance that lies between episodes (the variance of each episode's mean action over
    the total, mean over entries), for the working agents (the first `active`) and the lazy ones: about 1/length for
    actions drawn afresh each step, 1 for an action held all episode. act (T, N, A), first (T,) as a replay stores
    them (row t's prev_act is the action of the episode that row t belongs to; the rows that start one are left out)."""
    keep = first == 0
    episode, x = np.cumsum(first).astype(int)[keep], act[keep].reshape(int(keep.sum()), -1)
    sums = np.zeros((episode.max() + 1, x.shape[1]))
    np.add.at(sums, episode, x)
    means = sums / np.maximum(np.bincount(episode), 1)[:, None]
    share = (((means[episode] - x.mean(0)) ** 2).mean(0) / x.var(0)).reshape(act.shape[1:])  # (N, A)
    return float(share[:active].mean()), float(share[active:].mean())


def true_credit(pos, goal, first, active: int):
    """The true Eq. 9 credit of one step: r(branch 0) - r(branch i+1), r = -mean_i |clip(p_i + STEP a_i) - g_i| over
    the active agents. pos, goal: (B, N, A); first: (B, N+1, N, A). Returns (B, N); lazy agents get exactly 0."""
    moved = (pos[:, None, :active] + STEP * first[:, :, :active]).clamp(-1, 1)
    r = -(moved - goal[:, None, :active]).norm(dim=-1).mean(-1)  # (B, N+1)
    return r[:, :1] - r[:, 1:]


@torch.inference_mode()
def measure(wm, actor, batch, active: int, cf_horizon: int, draws: int, seed: int):
    """One row of the table (see the module's docstring)."""
    h, z = (v.flatten(0, 1) for v in wm.observe(batch["obs"], batch["prev_act"], batch["first"])[:2])
    obs = batch["obs"].flatten(0, 1)
    (B, N, A), gen = obs[..., :actor.mask.shape[-1]].shape, torch.Generator().manual_seed(seed)
    a = (torch.rand(B, N, A, generator=gen) * 2 - 1) * actor.mask
    masks = macd.macd_coalitions(N)[0]
    first = macd.coalition_actions(a, masks, 0.0)

    def credit(horizon):
        q = torch.stack([macd.counterfactual_q(wm, actor, ZeroCritic(), h, z, first, horizon, 1.0)
                         for _ in range(draws)]).mean(0)
        return q[:, :1] - q[:, 1:]

    adv, adv_h = credit(1), credit(cf_horizon)
    true = true_credit(obs[..., :A], obs[..., A:], first, active)
    prior = wm.probs(wm.prior(wm.recurrent(h[:, None].expand(-1, N + 1, -1, -1), z[:, None].expand(-1, N + 1, -1, -1),
                                           first)))  # (B, N+1, N, S, C)
    moved = 0.5 * (prior[:, 1:] - prior[:, :1]).abs().sum(-1).sum(-1).mean(0)  # (branch agent i, latent of agent j)
    own, others = moved.diagonal(), (moved.sum(1) - moved.diagonal()) / max(N - 1, 1)
    work, lazy = slice(0, active), slice(active, N)
    m, m_h = adv.abs().mean(0), adv_h.abs().mean(0)
    with np.errstate(invalid="ignore", divide="ignore"):  # nan while the reward head (zero at the start) is constant
        corr = np.mean([np.corrcoef(adv[:, i], true[:, i])[0, 1] for i in range(active)])
    return (f"{m[work].mean():.4f} | {m[lazy].mean():.4f} | {lazy_over_working(m, active):.2f} | "
            f"{true[:, work].abs().mean():.4f} | {corr:.2f} | {lazy_over_working(m_h, active):.2f} | "
            f"{own[work].mean():.3f} / {own[lazy].mean():.3f} | "
            f"{others[work].mean():.3f} / {others[lazy].mean():.3f}")


def main(argv):
    names = {"--" + f.name.replace("_", "-") for f in fields(Probe)}
    probe_flags = [a for a in argv if a.split("=")[0] in names]
    split = max((argv.index(a) for a in probe_flags), default=-1)  # the probe's flags first, then the script's
    while split + 1 < len(argv) and not argv[split + 1].startswith("--"):
        split += 1
    probe = tyro.cli(Probe, args=argv[:split + 1])
    grid = yaml.safe_load(open(os.path.join(ROOT, "results", "known_answer", "targets.yaml")))
    args = tyro.cli(macd.Args, args=["--scenario", "Targets", "--agent-conf", "4x2+2", *grid["extra"].split(),
                                     "--learning-starts", str(probe.data_steps), *argv[split + 1:]])
    try:
        args = macd.saved_args(probe.run) if probe.run else args
        macd.check_args(args)
        checkpoint = macd.load_checkpoint(probe.run, args) if probe.run else None
    except ValueError as e:
        sys.exit(f"error: {e}")
    if args.scenario != "Targets" or args.credit != "macd" or sorted(probe.updates) != probe.updates:
        sys.exit("error: the probe needs --scenario Targets, --credit macd (Eq. 9) and ascending --updates")
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    env = macd.make_env(args.scenario, args.agent_conf, args.agent_obsk, args.max_episode_steps)
    learner = macd.Learner(args, env, torch.device("cpu"))
    if checkpoint:
        if not probe.fresh:
            learner.load_state_dict(checkpoint["learner"])
        replay, whole = (macd.Replay(args.buffer_size, env.n_agents, env.obs_dim, env.act_dim, env.state_dim)
                         for _ in range(2))
        whole.load_state_dict(checkpoint["replay"])
        kept = {k: v[probe.skip_oldest:].clone() for k, v in checkpoint["replay"].items()}
        if probe.skip_oldest:
            kept["first"][0] = 1.0  # the oldest kept step starts a sequence: no action before it
        replay.load_state_dict(kept)
        data = (f"the replay ({whole.size} steps; trained on all but the oldest {probe.skip_oldest}) and "
                f"{'a fresh model' if probe.fresh else 'the model'} of {probe.run}")
    else:
        replay = fill_replay(macd, args, env, rng, probe.common_actions, probe.action_floor, probe.episode_actions)[0]
        data = f"{probe.data_steps} random steps" + (f" with |a| >= {probe.action_floor}" if probe.action_floor else "")
        whole = replay
        if probe.common_actions:
            corr = action_correlation(replay.data["prev_act"][:replay.size], replay.data["first"][:replay.size],
                                      env.active)
            data += (f", actions with a common part (c {probe.common_actions}: lazy with working agents' correlation "
                     f"per fifth {' '.join(f'{c:+.2f}' for c in corr)})")
        if probe.episode_actions:
            data += (f", actions with a part held per episode (e {probe.episode_actions}: share of their variance "
                     "between episodes, working agents %.2f, lazy %.2f)" % episode_share(
                         replay.data["prev_act"][:replay.size], replay.data["first"][:replay.size], env.active))
    batch = whole.sample(np.random.default_rng(args.seed + 1), 64, args.seq_len, "cpu")  # measured on all of it
    if checkpoint and not probe.fresh:  # Eq. 9 as the run computed it, before any update here
        d = learner.imagination_batch(whole, np.random.default_rng(args.seed + 2))
        first = macd.coalition_actions(d["a"], macd.macd_coalitions(env.n_agents)[0], learner.default_action)
        critic = learner.slow_critic if args.cf_critic == "slow" else learner.critic

        def eq9(v):  # A_i = Q(branch 0) - Q(branch i+1) with the bootstrap v, the same random numbers for every v
            torch.manual_seed(args.seed)
            with torch.inference_mode():
                q = macd.counterfactual_q(learner.wm, learner.actor, v, d["h"], d["z"], first, args.cf_horizon,
                                          args.gamma)
            return q[:, :1] - q[:, 1:]

        for name, adv in (("in full", learner.advantages(d)[0]), ("rewards alone", eq9(ZeroCritic())),
                          ("in full on the next line's random numbers", eq9(critic)),
                          ("each agent's own latent put back before V", eq9(OwnLatentPutBack(critic)))):
            m = adv.abs().mean(0)
            print(f"Eq. 9 on {len(adv)} imagined states, H_c = {args.cf_horizon}, {name}: lazy / working mean |A| "
                  f"{lazy_over_working(m, env.active):.2f} ({m[env.active:].mean():.4f} / "
                  f"{m[:env.active].mean():.4f})")
    print(f"Targets {args.agent_conf}, {data}, seed {args.seed}; reward credit of the first "
          f"step (working | lazy | lazy / working | true working | corr. with truth), H_c = {args.cf_horizon} rewards "
          "only (lazy / working), prior moved by an agent's own default action (own latent / others', working / lazy)")
    print("| model updates | working \\|A\\| | lazy \\|A\\| | lazy / working | true working \\|A\\| | corr. working | "
          f"H_c = {args.cf_horizon}: lazy / working | own latent moved | others' moved |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    done = 0
    for target in probe.updates:
        for _ in range(target - done):
            total, _ = learner.wm.loss(replay.sample(rng, args.model_batch_size, args.seq_len, "cpu"), args)
            learner.step("model", learner.wm_opt, learner.wm.parameters(), total)
        done = target
        row = measure(learner.wm, learner.actor, batch, env.active, args.cf_horizon, probe.draws, args.seed)
        print(f"| {target} | {row} |", flush=True)
    if checkpoint:
        corr = action_correlation(checkpoint["replay"]["prev_act"].numpy(), checkpoint["replay"]["first"].numpy(),
                                  env.active)
        print("the replay's actions, lazy with working agents' (mean correlation per fifth, oldest first): "
              + " ".join(f"{c:+.2f}" for c in corr))
        print("the replay's actions, share of their variance between episodes: working agents %.2f, lazy %.2f"
              % episode_share(checkpoint["replay"]["prev_act"].numpy(), checkpoint["replay"]["first"].numpy(),
                              env.active))


if __name__ == "__main__":
    main(sys.argv[1:])
