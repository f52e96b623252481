# MACD (Chai et al., AAMAS 2024), discrete actions, SMAC maps (SMAX or StarCraft II); paper to code: docs/method.md.
import copy
import glob
import json
import math
import os
import platform
import random
import re
import shlex
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

from envs.smac import check_env_args, make_env
from envs.targets import normalized_return


@dataclass
class Args:
    # --- common ---
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (first part of the run name)"""
    seed: int = 1
    """seed of Python, numpy, torch and the environment"""
    torch_deterministic: bool = True
    """use torch's deterministic algorithms"""
    cuda: bool = True
    """train on the GPU when torch sees one (CleanRL's convention); --no-cuda: on the CPU"""
    track: bool = False
    """log to Weights & Biases (wandb is imported only then; WANDB_MODE=offline works without network)"""
    wandb_project_name: str = "macd"
    """the wandb project"""
    wandb_entity: str | None = None
    """the wandb entity (team)"""
    runs_dir: str = "runs"
    """the folder under which runs/<run_name>/ is written"""
    save_model: bool = False
    """write runs/<run_name>/checkpoint.pt every --checkpoint-interval env steps, at the end and when stopped"""
    checkpoint_interval: int = 10_000
    """env steps between checkpoints (written at the first episode end after each multiple; 0: end and stop only)"""
    resume: str | None = None
    """continue the run in this run directory from its checkpoint.pt; its args.json gives the defaults of every flag"""
    eval_only: bool = False
    """with --resume: evaluate the saved policy (and --capture-video, --state-error-episodes) without training"""
    capture_video: bool = False
    """record the first battle of every evaluation to runs/<run_name>/videos/ (gif, JaxMARL's SMAX visualizer)"""
    video_credit_draws: int = 8
    """with --capture-video: the video shows beside each frame every agent's credit A_i of Eq. 9 at that step, the
    mean of this many estimates with their own random numbers, and their std as its noise band (videos/*.credit.csv
    holds the numbers)"""
    max_nonfinite: int = 10
    """stop the run, with a checkpoint, after this many non-finite losses or gradients of one network in a row"""

    # --- environment ---
    map_name: str = "2s3z"
    """SMAC map (Table 1: 2s3z, 3s_vs_4z, MMM, 3s5z, 3s_vs_5z, 5m_vs_6m; MMM needs --backend sc2)"""
    backend: Literal["smax", "sc2", "targets"] = "smax"
    """smax: JaxMARL's SMAX with its heuristic enemy; sc2: StarCraft II through oxwhirl's SMAC, difficulty 7;
    targets: the known-answer task of envs/targets.py (--map-name NxA or NxA+L)"""
    total_timesteps: int | None = None
    """environment steps of the whole run; default: the map's budget in Table 1, else 200000"""
    eval_interval: int = 10_000
    """evaluate the policy (sampled, then greedy actions) in a separate environment at the first episode end after
    every multiple of this many env steps, or at the end of the run where no episode end follows the multiple
    (0: never)"""

    eval_episodes: int = 32
    """battles per evaluation (32, as is usual on SMAC), with sampled actions and then as many with greedy ones"""
    win_rate_window: int = 32
    """training win rate over the last this many episodes"""
    reward_scale: float | None = None
    """multiplies the team reward stored for learning (logged returns stay the environment's); default 10 on smax,
    1 on sc2 and targets. A SMAX battle's reward tops at 2 (damage 1, win 1), SMAC's at 20 (its reward_scale_rate),
    the scale the authors' settings were tuned on; at x10 the reward head explained 37-52 % of SMAX 2s3z's reward
    variance against 2-23 % at x1, and one seed of three won (docs/results.md, experiment 3)"""
    default_action: Literal["zero", "noop"] = "zero"
    """d of Eq. 9: the zero vector (Sec. 3.2) or the one-hot of the map's stop / no-op action"""

    # --- Algorithm 1 schedule (authors' SMAC config, MAMBA's tuned one, REFERENCE.md section 2) ---
    learning_starts: int = 500
    """env steps of uniform random actions before learning (authors' code); Dreamer-style prefill"""
    train_every: int = 0
    """0: learn after every episode (Algorithm 1). N > 0: learn at the first episode end after every multiple of N
    env steps instead (a budget departure for short-episode maps on a CPU; fewer learning phases, same per phase)"""
    buffer_size: int = 250_000
    """replay capacity M_env in env steps (authors' code)"""
    model_epochs: int = 60
    """world-model updates after each episode (Algorithm 1 line 6; authors' code)"""
    model_batch_size: int = 40
    """sequences per world-model update (authors' code)"""
    seq_len: int = 20
    """length of replayed sequences, for the model and imagination starts (authors' code)"""
    imag_epochs: int = 4
    """imagination epochs after each episode (Algorithm 1 line 12; authors' code)"""
    imag_batch_size: int = 40
    """replayed sequences per imagination epoch: imag_batch_size x seq_len start states (authors' code)"""
    imag_horizon: int = 15
    """imagination horizon H (Eq. 8; authors' code)"""
    ppo_epochs: int = 5
    """PPO epochs per imagination epoch (Algorithm 1 line 16), each with freshly computed Eq. 9 advantages unless
    --cf-every imag-epoch"""
    ppo_minibatch_size: int = 2000
    """imagined states per PPO minibatch (authors' continuous config; their SMAC config gives none)"""
    cf_batch_size: int = 1536
    """branch rollouts per batched counterfactual rollout (start states x branches per start state); bounds memory
    only (1536 = 512 HalfCheetah 2x3 start states x 3 branches, 2x faster here than 4800, docs/performance.md)"""
    cf_every: Literal["ppo-epoch", "imag-epoch"] = "ppo-epoch"
    """when Eq. 9 is computed: in every PPO epoch with the up-to-date policy (Algorithm 1 line 17, and the authors'
    MaMuJoCo learner), or once per imagination epoch before its PPO epochs (the authors' SMAC learner, REFERENCE.md
    section 2: --ppo-epochs times fewer branch rollouts)"""
    credit_noise_states: int = 128
    """imagined states per imagination epoch whose advantages are computed a second time, with random numbers of an
    independent stream, to tell the credit's signal from its noise (credit/signal_agent*, noise_agent*, snr_agent*;
    docs/runs.md); the run's own random numbers stay as they were, so the run is the same with or without (0: off)"""
    cf_critic: Literal["slow", "online"] = "slow"
    """the critic whose V(x'_{t+H_c}) ends Eq. 9's Q: the slow EMA target critic, as Eq. 8's targets, or the online
    one (paper silent)"""
    critic_branch_states: bool = False
    """also train the critic on a second imagined rollout from the same start states in which one agent of each,
    drawn at random, plays Eq. 9's default action d at the first step, as in a branch of Eq. 9: V then learns the
    states where Eq. 9 reads it (the actor learns from the first rollout alone; paper silent)"""
    actor_warmup: int = 0
    """learning phases, from the first, in which the world model and the critic learn but the actor does not (and no
    credit is computed): the actor trusts Eq. 9 only after the model and the critic have fit this long (paper
    silent)"""
    cf_horizon: int = 8
    """counterfactual horizon H_c of Eq. 9 (paper Fig. 6: 8 is best; the authors' SMAC code uses 1).
    0 = critic only: A_i = V(x'_1) - V(x'_1 with d
    for agent i) after one imagined transition, no reward term"""

    # --- ablations of Sec. 4.2 (defaults: MACD as the paper defines it) ---
    credit: Literal["macd", "rmco", "coma", "shapley"] = "macd"
    """credit assignment: macd = Eq. 9; rmco = G_t - V(x_t) for every agent, no counterfactual rollouts (MACD-RMCO);
    coma = Eq. 2 with the world model's Q(.; H_c) (MACD-COMA); shapley = Eq. 3-4 with it (MACD-Shapley)"""
    shapley_exact_max: int = 6
    """MACD-Shapley sums Eq. 4 over all 2^N coalitions while N <= this; beyond it, a Monte-Carlo estimate"""
    shapley_samples: int = 16
    """agent orderings of the Monte-Carlo Shapley estimate (paper silent; at most 2 + 16 (N-1) branches)"""
    world_model: Literal["cide", "dide"] = "cide"
    """cide: the centralized global-state predictor p(s_t | x_t) (Sec. 3.1); dide: per-agent local-observation
    predictors p(o_{i,t} | x_{i,t}) instead (MACD-DIDE, Sec. 4.2); reward and continuation stay centralized"""
    state_error_episodes: int = 0
    """after training, Fig. 5b over this many real episodes (paper: 256): global-state prediction error against the
    imagination horizon, to state_error.csv and state_error.png in the run directory (0: off)"""
    state_error_horizon: int = 50
    """imagination steps of the Fig. 5b diagnostic (Fig. 5: up to 50)"""
    state_error_context: int = 15
    """real steps the posterior filters before the imagined ones start (Fig. 5a: 15)"""

    # --- losses and optimisation ---
    gamma: float = 0.99
    """discount (authors' code)"""
    gae_lambda: float = 1.0
    """lambda of the critic target; 1.0 is Eq. 8 (imagined rewards to the horizon plus gamma^H V); the authors'
    code uses 0.95"""
    beta_dyn: float = 0.5
    """weight of L_dyn (Eq. 5)"""
    beta_rep: float = 0.1
    """weight of L_rep (Eq. 5)"""
    free_nats: float = 1.0
    """free bits of both KL terms, max(free_nats, KL) (DreamerV3; the paper's Eq. 6 and the authors' code have none)"""
    free_nats_scope: Literal["agent", "joint"] = "agent"
    """where the free bits apply: to each agent's KL (N free nats in all) or once to the joint latent's (DreamerV3's
    1 nat per step for the whole latent)"""
    unimix: float = 0.01
    """uniform mixture of the latent and actor categoricals (DreamerV3)"""
    model_lr: float = 2e-4
    """world-model learning rate (authors' code)"""
    actor_lr: float = 5e-4
    """actor learning rate (authors' code)"""
    critic_lr: float = 5e-4
    """critic learning rate (authors' code)"""
    max_grad_norm: float = 100.0
    """gradient clipping of every network (authors' code)"""
    clip_coef: float = 0.2
    """PPO clip epsilon of Eq. 12 (authors' code)"""
    ent_coef: float = 0.001
    """initial entropy bonus (authors' code)"""
    ent_decay: float = 0.99998
    """entropy bonus multiplied by this after every actor update (the authors' SMAC learner applies it)"""
    precision: Literal["fp32", "bf16"] = "fp32"
    """bf16: imagination and counterfactual rollouts (no gradients) autocast to bfloat16, 1.3x faster with AMX here;
    heads, latent and action distributions, and every update stay fp32 (docs/performance.md)"""
    adv_norm: Literal["std", "agent-std", "return-range"] = "std"
    """what Eq. 12 sees of the advantages (paper silent): "std": (A - mean A) / (std A + adv_eps) over the batch
    and all agents, as the authors' counterfactual learners; "agent-std": centred per agent instead, so that an
    agent without effect keeps exactly 0; "return-range": A / max(1, P95 - P5 of the Eq. 8 targets), DreamerV3's
    scale, not centred (docs/results.md, short runs)"""
    adv_eps: float = 0.01
    """added to the std by "std" and "agent-std", so that noise-sized advantages stay small (authors' code: 1e-4;
    0.01 scored 0.95 and 0.85 against 0.73 and 0.66 on the discrete known-answer task, docs/known_answer.md)"""
    critic_ema: float = 0.02
    """fraction of the slow target critic moved towards the critic after each update (authors' code)"""

    # --- network sizes (authors' MaMuJoCo config, as REFERENCE.md gives no SMAC sizes; DreamerV3 latents) ---
    hidden_dim: int = 256
    """width of every MLP, of the observation embedding and of the Transformer tokens"""
    deter_dim: int = 256
    """GRU state h_{i,t}"""
    stoch_groups: int = 32
    """categorical latents per agent"""
    stoch_classes: int = 32
    """classes of each categorical latent"""
    mlp_layers: int = 2
    """hidden layers of every MLP head"""
    model_agent_id: Literal["comm", "recurrent", "action"] = "comm"
    """where the world model is told which agent a token is: comm: as a first-layer bias of its per-agent networks
    (observation encoder, communication block, predictors' trunk); recurrent: also as an input of the GRU, the prior
    and the posterior, so that the recurrence itself can tell agents apart, e.g. learn that one agent's action moves
    nothing; action: also by a matrix of each agent's own (initialised to the identity) that maps its action before
    the communication block, whose weights the agents share, so that one agent's action can be scaled to nothing
    (paper silent)"""
    action_map_l1: float = 0.0
    """with --model-agent-id action: lambda of lambda sum_i |M_i|_1 added to the world model's loss, a sparsity prior
    that scales the actions the data give no reason to keep towards nothing (paper silent)"""
    gru: Literal["plain", "layernorm"] = "plain"
    """recurrent cell f of MA-RSSM: torch's GRUCell, or DreamerV3's GRU (one linear layer for all gates, then
    LayerNorm; the paper puts layer normalisation between layers)"""
    comm_layers: int = 3
    """Transformer layers of the communication block g (authors' code)"""
    model_dropout: float = 0.0
    """dropout in the communication block g while the world model trains (its residual branches, attention weights
    and feed-forward layer); every rollout and real step sees the whole network. 0: none (DreamerV3); the authors'
    transition uses 0.1"""
    pred_layers: int = 1
    """Transformer layers of the centralized predictors (the paper gives no depth; one, like the authors' critic)"""
    critic_layers: int = 1
    """Transformer layers of the critic (authors' code: one attention layer)"""
    heads: int = 8
    """attention heads of every Transformer (authors' code)"""
    ff_dim: int = 512
    """feed-forward width of every Transformer layer (2 x hidden; torch's default 2048 is 2.6x slower, REFERENCE.md)"""
    twohot_bins: int = 255
    """twohot bins of the reward and critic heads (DreamerV3)"""
    twohot_range: float = 20.0
    """bins span [-range, range] in symlog space (DreamerV3)"""


TABLE1_STEPS = {"2s3z": 50_000, "3s_vs_4z": 100_000, "MMM": 100_000, "3s5z": 200_000, "3s_vs_5z": 200_000,
                "5m_vs_6m": 200_000}


def check_args(args: Args) -> None:
    """Raise ValueError, one line, for input that cannot run."""
    check_env_args(args.map_name, args.backend)
    if args.total_timesteps is None:
        args.total_timesteps = TABLE1_STEPS.get(args.map_name, 200_000)
    if args.reward_scale is None:
        args.reward_scale = 10.0 if args.backend == "smax" else 1.0
    positive = ["total_timesteps", "win_rate_window", "buffer_size", "model_batch_size", "seq_len", "imag_batch_size",
                "imag_horizon", "ppo_minibatch_size", "cf_batch_size", "hidden_dim", "deter_dim", "stoch_groups",
                "stoch_classes", "heads", "ff_dim", "twohot_bins", "comm_layers", "pred_layers", "critic_layers",
                "shapley_samples", "state_error_horizon", "state_error_context", "max_nonfinite", "reward_scale",
                "video_credit_draws"]
    non_negative = ["cf_horizon", "learning_starts", "model_epochs", "imag_epochs", "ppo_epochs", "mlp_layers",
                    "eval_interval", "eval_episodes", "train_every", "shapley_exact_max", "state_error_episodes",
                    "checkpoint_interval", "adv_eps", "credit_noise_states", "actor_warmup", "action_map_l1"]
    for name in positive:
        if getattr(args, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    for name in non_negative:
        if getattr(args, name) < 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if args.hidden_dim % args.heads:
        raise ValueError(f"--hidden-dim {args.hidden_dim} must be divisible by --heads {args.heads}")
    if args.seq_len > args.buffer_size:
        raise ValueError(f"--seq-len {args.seq_len} exceeds --buffer-size {args.buffer_size}")
    if not 0.0 <= args.gae_lambda <= 1.0 or not 0.0 < args.gamma <= 1.0:
        raise ValueError("--gamma must be in (0, 1] and --gae-lambda in [0, 1]")
    if not 0.0 <= args.model_dropout < 1.0:
        raise ValueError(f"--model-dropout must be in [0, 1), got {args.model_dropout}")
    if args.action_map_l1 and args.model_agent_id != "action":
        raise ValueError("--action-map-l1 penalises the action maps of --model-agent-id action; give that too")
    if args.eval_only and not args.resume:
        raise ValueError("--eval-only evaluates a saved run: give it --resume runs/<run_name>")
    if args.capture_video and args.backend != "smax":
        raise ValueError("--capture-video draws SMAX battles only; for StarCraft II use its own replays "
                         "(StarCraft2Env.save_replay)")
    if args.default_action == "noop" and args.backend == "targets":
        raise ValueError("--default-action noop: the targets backend has no no-op action; use zero")
    if args.world_model == "dide" and args.state_error_episodes:
        raise ValueError("--state-error-episodes with --world-model dide needs a map from local observations to the "
                         "global state, which SMAC maps lack; use it with cide")


# ---------------------------------------------------------------------------------------------------------------
# Math helpers: symlog, twohot (Eq. 7), KL with free bits (Eq. 6), returns (Eq. 8)
# ---------------------------------------------------------------------------------------------------------------
def symlog(x):
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x):
    return torch.sign(x) * torch.expm1(x.abs())


class TwoHot(nn.Module):
    """Eq. 7: a scalar y as weights on the two bins around symlog(y); decoded as symexp(softmax(l)^T b)."""

    def __init__(self, bins: int, limit: float):
        super().__init__()
        self.register_buffer("bins", torch.linspace(-limit, limit, bins))

    def encode(self, y):
        y = symlog(y).clamp(self.bins[0], self.bins[-1])
        k = (torch.bucketize(y, self.bins, right=True) - 1).clamp(0, len(self.bins) - 2)  # b_k <= y < b_{k+1}
        lo, hi = self.bins[k], self.bins[k + 1]
        w_hi = (y - lo) / (hi - lo)  # |b_k - y| / |b_{k+1} - b_k|
        target = torch.zeros(*y.shape, len(self.bins), device=y.device)
        target.scatter_(-1, k.unsqueeze(-1), (1 - w_hi).unsqueeze(-1))
        target.scatter_add_(-1, (k + 1).unsqueeze(-1), w_hi.unsqueeze(-1))
        return target

    def decode(self, logits):
        return symexp((torch.softmax(logits.float(), -1) * self.bins).sum(-1))  # fp32 also under bf16 autocast

    def loss(self, logits, y):
        """-ln p(y | logits): cross-entropy against twohot(symlog(y))."""
        return -(self.encode(y) * torch.log_softmax(logits, -1)).sum(-1)


def categorical_kl(p, log_p, log_q):
    """KL(p || q) of (..., groups, classes) categoricals from p and both log-probabilities, summed over the groups."""
    return (p * (log_p - log_q)).sum((-2, -1))


def kl_losses(post, prior, free_nats: float, scope: str = "agent"):
    """Eq. 6 with DreamerV3's free bits, L_dyn = max(free, KL[sg(q) || p]), L_rep = max(free, KL[q || sg(p)]), on
    (..., N, groups, classes) logits. The joint latent's KL is the sum of the agents' KLs: scope 'agent' floors each
    agent's KL before the sum, 'joint' floors the sum. Returns (...)."""
    q, log_q, log_p = torch.softmax(post, -1), torch.log_softmax(post, -1), torch.log_softmax(prior, -1)
    dyn = categorical_kl(q.detach(), log_q.detach(), log_p)  # (..., N): the two KLs differ only in their gradients
    rep = categorical_kl(q, log_q, log_p.detach())
    if scope == "joint":
        return dyn.sum(-1).clamp(min=free_nats), rep.sum(-1).clamp(min=free_nats)
    return dyn.clamp(min=free_nats).sum(-1), rep.clamp(min=free_nats).sum(-1)


def lambda_return(rewards, discounts, values, lam):
    """Targets G_t for t = 0..H-1 from rewards r_{t+1}, discounts gamma*c_{t+1} (H, ...) and values V(x_{t+1}) (H, ...).
    lam = 1 gives Eq. 8, sum_k gamma^k r_{t+k+1} + gamma^{H-t} V(x_H), up to the end of the imagined trajectory."""
    out, g = [], values[-1]
    for t in reversed(range(len(rewards))):
        g = rewards[t] + discounts[t] * ((1 - lam) * values[t] + lam * g)
        out.append(g)
    return torch.stack(out[::-1])


def imagination_weights(start_cont, cont):
    """Weights (H, B) of the imagined states x_0..x_{H-1} in Eq. 8 and Eq. 12: the chance that the trajectory has
    not ended by x_k, w_k = c_0 c_1 ... c_k, with c_0 the replayed start state's continuation (0 at a terminal
    state, which no real transition leaves) and c_1..c_{H-1} = cont[:-1] predicted at x_1..x_{H-1} (DreamerV3)."""
    return torch.cat([start_cont[None], cont[:-1]]).cumprod(0)


def mlp(inp: int, out: int, hidden: int, layers: int, zero_out: bool = False) -> nn.Sequential:
    """Linear -> LayerNorm -> SiLU per hidden layer (Sec. 3.1, 'Network structure'), then a linear output."""
    mods, d = [], inp
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.LayerNorm(hidden), nn.SiLU()]
        d = hidden
    mods.append(nn.Linear(d, out))
    if zero_out:  # DreamerV3: reward and critic outputs start at zero
        nn.init.zeros_(mods[-1].weight)
        nn.init.zeros_(mods[-1].bias)
    return nn.Sequential(*mods)


def per_agent(net: nn.Sequential, x, latent: tuple[int, int, int] | None = None):
    """net([x_i, one-hot id of agent i]) for per-agent inputs x (..., N, D): parameters are shared across agents.
    The id's columns of the first layer's weight are added as a per-agent bias instead of concatenated (same sum);
    latent = (start, S, C): x holds a latent z from column start on (latent_linear)."""
    first, n = net[0], x.shape[-2]
    return net[1:](latent_linear(x, first.weight[:, :-n], first.bias, latent) + first.weight[:, -n:].T)


GATHER_ROWS = 512  # below it the plain product is faster: the gathers' table (z's weight block, transposed) is copied
                   # anew in each call, which costs about what 256 rows' product does (HalfCheetah 2x3's sizes)


def latent_linear(x, weight, bias, latent: tuple[int, int, int] | None):
    """F.linear(x, weight, bias) for x whose columns start .. start + S*C hold a latent z of S one-hot groups of C
    classes (latent = (start, S, C)). In inference mode (the rollouts, where every z is a sample: one 1 per group, or
    all 0 where an episode starts) and for at least GATHER_ROWS rows, z's block of the product is the sum of the S
    weight columns that z selects: S additions a row instead of S*C multiply-adds, the same sum up to float rounding."""
    if latent is None or not torch.is_inference_mode_enabled() or x[..., 0].numel() < GATHER_ROWS:
        return F.linear(x, weight, bias)
    start, S, C = latent
    stop = start + S * C
    # z's class in each group, counted from 1 (0: the group is all 0), by one product with a (S, S*C) matrix
    classes = torch.block_diag(*[torch.arange(1, C + 1, dtype=x.dtype, device=x.device)] * S)
    index = F.linear(x[..., start:stop], classes).long() + (C + 1) * torch.arange(S, device=x.device)
    table = F.pad(weight[:, start:stop].T.unflatten(0, (S, C)), (0, 0, 1, 0)).flatten(0, 1)  # a zero row per group
    out = F.embedding_bag(index.flatten(0, -2), table, mode="sum").view(*x.shape[:-1], -1)
    for cols in (slice(0, start), slice(stop, x.shape[-1])):  # the columns before and after z
        if cols.stop > cols.start:
            out = F.linear(x[..., cols], weight[:, cols]) + out
    return out + bias


class LayerNormGRUCell(nn.Module):
    """DreamerV3's GRU: gates from one linear layer over [input, h] and a LayerNorm; the update gate starts biased
    towards keeping h (sigmoid(u - 1))."""

    def __init__(self, inp: int, hidden: int):
        super().__init__()
        self.linear = nn.Linear(inp + hidden, 3 * hidden, bias=False)
        self.norm = nn.LayerNorm(3 * hidden)

    def forward(self, x, h):
        reset, cand, update = self.norm(self.linear(torch.cat([x, h], -1))).chunk(3, -1)
        cand = torch.tanh(torch.sigmoid(reset) * cand)
        update = torch.sigmoid(update - 1)
        return update * cand + (1 - update) * h


class AgentTransformer(nn.Module):
    """Transformer encoder over the N agent tokens (Sec. 3.1): (..., N, inp) -> (..., N, dim). Dropout p only where
    gradients are recorded (a training update), so that imagined rollouts never depend on it (whether the authors'
    0.1 acts in their imagination depends on their train/eval mode, unverified); DreamerV3 uses none; default 0."""

    def __init__(self, inp: int, n_agents: int, dim: int, layers: int, heads: int, ff: int,
                 latent: tuple[int, int, int] | None = None, dropout: float = 0.0):
        super().__init__()
        self.latent, self.dropout = latent, dropout  # where the tokens hold a latent z (per_agent); dropout p
        self.embed = nn.Sequential(nn.Linear(inp + n_agents, dim), nn.LayerNorm(dim), nn.SiLU())
        layer = nn.TransformerEncoderLayer(dim, heads, ff, dropout=0.0, activation=F.silu, batch_first=True,
                                           norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers, norm=nn.LayerNorm(dim), enable_nested_tensor=False)

    def forward(self, x):
        """The encoder's pre-norm layers written out (its parameters, its arithmetic): faster for a few tokens than
        the general path of nn.TransformerEncoderLayer, which reshapes for padding masks and nested tensors."""
        p = self.dropout if torch.is_grad_enabled() else 0.0
        drop = (lambda v: F.dropout(v, p)) if p else (lambda v: v)  # nn.TransformerEncoderLayer's three places
        e = per_agent(self.embed, x, self.latent)
        for layer in self.encoder.layers:
            e = e + drop(self.attention(layer.self_attn, layer.norm1(e), p))
            e = e + drop(layer.linear2(drop(F.silu(layer.linear1(layer.norm2(e))))))
        return self.encoder.norm(e)

    @staticmethod
    def attention(mha: nn.MultiheadAttention, x, dropout: float = 0.0):
        """Multi-head self-attention over the agent axis: x (..., N, dim) -> (..., N, dim); dropout on its weights."""
        qkv = F.linear(x, mha.in_proj_weight, mha.in_proj_bias).unflatten(-1, (3, mha.num_heads, -1))
        q, k, v = qkv.transpose(-2, -4).unbind(-3)  # each (..., heads, N, dim / heads)
        return mha.out_proj(F.scaled_dot_product_attention(q, k, v, dropout_p=dropout).transpose(-2, -3).flatten(-2))


# ---------------------------------------------------------------------------------------------------------------
# MA-RSSM (Sec. 3.1) and the centralized predictors (Fig. 1b)
# ---------------------------------------------------------------------------------------------------------------
class WorldModel(nn.Module):
    """Shapes: (B, N, .) per step, (T, B, N, .) per sequence; x_{i,t} = [h_{i,t}, z_{i,t}] with z flattened."""

    def __init__(self, args: Args, env):
        super().__init__()
        H, S, C = args.hidden_dim, args.stoch_groups, args.stoch_classes
        n_agents, obs_dim, act_dim = env.n_agents, env.obs_dim, env.act_dim
        self.n_agents, self.deter_dim, self.groups, self.classes = n_agents, args.deter_dim, S, C
        self.unimix, self.world_model = args.unimix, args.world_model
        self.x_dim = args.deter_dim + S * C
        self.encoder = mlp(obs_dim + n_agents, H, H, args.mlp_layers)  # per-agent embedding of o_{i,t}
        self.latent = (args.deter_dim, S, C)  # where x = [h, z] holds z (per_agent)
        self.comm = AgentTransformer(S * C + act_dim, n_agents, H, args.comm_layers, args.heads, args.ff_dim,
                                     (0, S, C), args.model_dropout)
        self.recurrent_id = args.model_agent_id == "recurrent"
        ids = n_agents if self.recurrent_id else 0  # one-hot id inputs of the GRU, prior and posterior
        # --model-agent-id action: agent i's action enters the communication block as M_i a_i
        self.action_maps = nn.Parameter(torch.eye(act_dim).repeat(n_agents, 1, 1)) \
            if args.model_agent_id == "action" else None
        self.gru = (nn.GRUCell if args.gru == "plain" else LayerNormGRUCell)(H + ids, args.deter_dim)
        self.prior_net = mlp(args.deter_dim + ids, S * C, H, 1)
        self.post_net = mlp(args.deter_dim + H + ids, S * C, H, 1)
        self.trunk = AgentTransformer(self.x_dim, n_agents, H, args.pred_layers, args.heads, args.ff_dim, self.latent)
        if args.world_model == "cide":  # the centralized global-state predictor p(s_t | x_t) (Sec. 3.1)
            self.state_head = mlp(H, env.state_dim, H, args.mlp_layers)
        else:  # MACD-DIDE (Sec. 4.2): local-observation predictors p(o_{i,t} | x_{i,t}), shared by the agents
            self.obs_head = mlp(self.x_dim + n_agents, obs_dim, H, args.mlp_layers)
            self.register_buffer("obs_mask", torch.as_tensor(env.obs_mask))
            if env.obs_index is not None:  # predicted observations -> state: mean over the agents that see an entry
                where = F.one_hot(torch.as_tensor(env.obs_index + 1), env.state_dim + 1)[..., 1:].flatten(0, 1).float()
                self.register_buffer("obs_to_state", where / where.sum(0).clamp(min=1))
        self.reward_head = mlp(H, args.twohot_bins, H, args.mlp_layers, zero_out=True)
        self.cont_head = mlp(H, 1, H, args.mlp_layers)
        # available-action predictor (MAMBA's; the paper is silent): one Bernoulli per action and agent from x_{i,t}
        self.avail_head = mlp(self.x_dim + n_agents, act_dim, H, args.mlp_layers)
        self.twohot = TwoHot(args.twohot_bins, args.twohot_range)

    def initial(self, batch: int, device):
        return (torch.zeros(batch, self.n_agents, self.deter_dim, device=device),
                torch.zeros(batch, self.n_agents, self.groups * self.classes, device=device))

    def probs(self, raw):
        """(..., S*C) -> (..., S, C) probabilities of the latent categoricals with 1% unimix (DreamerV3)."""
        probs = torch.softmax(raw.float().unflatten(-1, (self.groups, self.classes)), -1)
        return (1 - self.unimix) * probs + self.unimix / self.classes

    def logits(self, raw):
        """Their log-probabilities, for the KL terms of Eq. 6."""
        return self.probs(raw).log()

    def sample(self, probs, uniform=None):
        """One-hot sample of each of the S groups by inverse CDF: the first class whose cumulative probability
        reaches one uniform number (C times fewer random numbers than Gumbel-max, and no logarithms; the clamp catches
        a cumulative sum that rounds below 1). Straight-through gradients where gradients are recorded. `uniform`
        (..., S), or a shape that broadcasts to it, lets branches share their randomness."""
        uniform = torch.rand(probs.shape[:-1], device=probs.device) if uniform is None else uniform
        index = (probs.cumsum(-1) < uniform.unsqueeze(-1)).sum(-1, keepdim=True).clamp(max=self.classes - 1)
        onehot = torch.zeros_like(probs).scatter_(-1, index, 1.0)
        if torch.is_grad_enabled():
            onehot = onehot + probs - probs.detach()
        return onehot.flatten(-2)

    def recurrent(self, h, z, a):
        """Communication block e_t = g(z_{t-1}, a_{t-1}) over agents, recurrent model h_{i,t} = f(h_{i,t-1}, e_{i,t})"""
        if self.action_maps is not None:  # M_i a_i: (..., N, A) x (N, A, A)
            a = (self.action_maps @ a.unsqueeze(-1)).squeeze(-1)
        e = self.comm(torch.cat([z, a], -1))
        if self.recurrent_id:  # --model-agent-id recurrent: [e_{i,t}, one-hot id of agent i]
            e = torch.cat([e, torch.eye(self.n_agents, device=e.device).expand(*e.shape[:-1], -1)], -1)
        return self.gru(e.flatten(0, -2), h.flatten(0, -2)).view_as(h)

    def prior(self, h):
        """Logits of the transition predictor p(z_{i,t} | h_{i,t}) (with agent i's id: --model-agent-id recurrent)."""
        return per_agent(self.prior_net, h) if self.recurrent_id else self.prior_net(h)

    def img_step(self, h, z, a, uniform=None):
        """One imagined step: the recurrent model, then the transition predictor z_{i,t} ~ p(z | h_{i,t})."""
        h = self.recurrent(h, z, a)
        return h, self.sample(self.probs(self.prior(h)), uniform)

    def obs_step(self, h, z, a, embed, first):
        """One posterior step on real data; h, z, a are zeroed where an episode starts (first = 1)."""
        keep = (1.0 - first).view(-1, 1, 1)
        h = self.recurrent(h * keep, z * keep, a * keep)
        x = torch.cat([h, embed], -1)
        post = self.probs(per_agent(self.post_net, x) if self.recurrent_id else self.post_net(x))  # q(z | h, o)
        return h, self.sample(post), post.log()

    def embed(self, obs):
        return per_agent(self.encoder, symlog(obs))

    def observe(self, obs, prev_act, first):
        """Posterior filter over replayed sequences (T, B, N, .); returns h, z, prior and posterior logits."""
        embed = self.embed(obs)
        h, z = self.initial(obs.shape[1], obs.device)
        out = []
        for t in range(obs.shape[0]):
            h, z, post = self.obs_step(h, z, prev_act[t], embed[t], first[t])
            out.append((h, z, post))
        h, z, post = (torch.stack(v) for v in zip(*out))
        return h, z, self.logits(self.prior(h)), post  # the prior of every step at once: it needs only h

    def features(self, h, z):
        """Centralized trunk: Transformer over all agents' x_{i,t}, mean-pooled into one system feature."""
        return self.trunk(torch.cat([h, z], -1)).mean(-2)

    def reward_cont(self, h, z):
        """Predicted team reward r_t and continuation probability c_t from the joint model state x_t."""
        f = self.features(h, z)
        return self.twohot.decode(self.reward_head(f)), torch.sigmoid(self.cont_head(f).float()).squeeze(-1)

    def avail(self, h, z, uniform=None):
        """Imagined available actions (..., N, A): each action a Bernoulli sample of the predicted probability, as
        MAMBA (REFERENCE.md section 2; a 0.5 threshold blocked nearly every attack of SMAX 2s3z, docs/method.md),
        and the likeliest one always, so that an imagined agent can always act. `uniform` (same shape) lets
        counterfactual branches share their samples."""
        logits = per_agent(self.avail_head, torch.cat([h, z], -1), self.latent).float()
        uniform = torch.rand_like(logits) if uniform is None else uniform
        return (uniform < torch.sigmoid(logits)) | F.one_hot(logits.argmax(-1), logits.shape[-1]).bool()

    def predict_state(self, h, z):
        """The global state s_t predicted from x_t (Fig. 5b): CIDE's state predictor, or DIDE's predicted local
        observations mapped onto the state entries they copy."""
        if self.world_model == "cide":
            return symexp(self.state_head(self.features(h, z)))
        return symexp(per_agent(self.obs_head, torch.cat([h, z], -1), self.latent)).flatten(-2) @ self.obs_to_state

    def loss(self, batch, args: Args):
        """Eq. 5/6: L_pred + beta_dyn L_dyn + beta_rep L_rep, averaged over (T, B)."""
        h, z, prior, post = self.observe(batch["obs"], batch["prev_act"], batch["first"])
        f = self.features(h, z)
        kl_dyn, kl_rep = kl_losses(post, prior, args.free_nats, args.free_nats_scope)  # (T, B)
        if self.world_model == "cide":  # -ln p(s_t | x_t): unit Gaussian in symlog space
            pred = {"pred_state": 0.5 * (self.state_head(f) - symlog(batch["state"])).pow(2).sum(-1).mean()}
        else:  # -sum_i ln p(o_{i,t} | x_{i,t}), the same Gaussian, padded entries left out
            err = per_agent(self.obs_head, torch.cat([h, z], -1), self.latent) - symlog(batch["obs"])
            pred = {"pred_obs": 0.5 * (err.pow(2) * self.obs_mask).sum((-2, -1)).mean()}
        losses = pred | {
            "pred_reward": self.twohot.loss(self.reward_head(f), batch["reward"]).mean(),
            "pred_cont": F.binary_cross_entropy_with_logits(self.cont_head(f).squeeze(-1), batch["cont"]),
            "pred_avail": F.binary_cross_entropy_with_logits(
                per_agent(self.avail_head, torch.cat([h, z], -1), self.latent), batch["avail"],
                reduction="none").sum((-2, -1)).mean(),
            "dyn": kl_dyn.mean(),
            "rep": kl_rep.mean(),
        }
        if args.action_map_l1:  # --action-map-l1: the sparsity prior on the action maps M_i
            losses["action_map_l1"] = self.action_maps.abs().sum()
        scales = {"pred_state": 1.0, "pred_obs": 1.0, "pred_reward": 1.0, "pred_cont": 1.0, "pred_avail": 1.0,
                  "dyn": args.beta_dyn, "rep": args.beta_rep, "action_map_l1": args.action_map_l1}
        assert losses.keys() <= scales.keys()
        return sum(scales[k] * v for k, v in losses.items()), losses


# ---------------------------------------------------------------------------------------------------------------
# Actor pi_i(a_i | x_{i,t}) (decentralized execution, Sec. 3.2) and critic V(x_t; psi) (Eq. 8)
# ---------------------------------------------------------------------------------------------------------------
class Actor(nn.Module):
    """Categorical pi_i(a_i | x_{i,t}) over the available actions, with 1% unimix among them (DreamerV3); an
    unavailable action has probability 0 and is never sampled. Actions are one-hot vectors (..., N, A)."""

    def __init__(self, args: Args, x_dim: int, n_agents: int, n_actions: int):
        super().__init__()
        self.net = mlp(x_dim + n_agents, n_actions, args.hidden_dim, args.mlp_layers)
        self.latent = (args.deter_dim, args.stoch_groups, args.stoch_classes)  # where x = [h, z] holds z
        self.unimix = args.unimix

    def log_probs(self, x, avail):
        """log pi_i(. | x_i) over all actions, -inf where unavailable; avail is a bool mask (..., N, A)."""
        probs = torch.softmax(per_agent(self.net, x, self.latent).float().masked_fill(~avail, -torch.inf), -1)
        probs = (1 - self.unimix) * probs + self.unimix * avail / avail.sum(-1, keepdim=True)
        return torch.where(avail, torch.log(torch.where(avail, probs, 1.0)), -torch.inf)  # no log(0) in backward

    def sample(self, x, avail, uniform=None):
        """Returns the one-hot action a (..., N, A) twice (the second is what the PPO ratio is taken of) and
        log pi_i(a_i) (..., N). `uniform` (..., N, A) lets counterfactual branches share their Gumbel noise."""
        logp = self.log_probs(x, avail)
        uniform = torch.rand_like(logp) if uniform is None else uniform
        idx = (logp - torch.log(-torch.log(uniform.clamp(1e-20, 1 - 1e-7)))).argmax(-1, keepdim=True)
        a = torch.zeros_like(logp).scatter_(-1, idx, 1.0)
        return a, a, logp.gather(-1, idx).squeeze(-1)

    def log_prob_entropy(self, x, a, avail):
        logp = self.log_probs(x, avail)
        entropy = -(logp.exp() * logp.masked_fill(~avail, 0.0)).sum(-1)
        return logp.gather(-1, a.argmax(-1, keepdim=True)).squeeze(-1), entropy

    def greedy(self, x, avail):
        logp = self.log_probs(x, avail)
        return torch.zeros_like(logp).scatter_(-1, logp.argmax(-1, keepdim=True), 1.0)


class Critic(nn.Module):
    """V(x_t; psi) over the joint model states (Sec. 3.2), twohot symlog output (Eq. 8)."""

    def __init__(self, args: Args, x_dim: int, n_agents: int):
        super().__init__()
        self.trunk = AgentTransformer(x_dim, n_agents, args.hidden_dim, args.critic_layers, args.heads, args.ff_dim,
                                      (args.deter_dim, args.stoch_groups, args.stoch_classes))
        self.head = mlp(args.hidden_dim, args.twohot_bins, args.hidden_dim, args.mlp_layers, zero_out=True)
        self.twohot = TwoHot(args.twohot_bins, args.twohot_range)

    def logits(self, h, z):
        return self.head(self.trunk(torch.cat([h, z], -1)).mean(-2))

    def value(self, h, z):
        return self.twohot.decode(self.logits(h, z))


# ---------------------------------------------------------------------------------------------------------------
# Imagination rollout (Fig. 1c) and counterfactual rollout (Eq. 9)
# ---------------------------------------------------------------------------------------------------------------
#   replay posterior x_0 --a_0--> x_1 --a_1--> ... --a_{H-1}--> x_H        (imagine)
#                               r_1, c_1 from x_1 ...   r_H, c_H from x_H
#   Eq. 9 from each x_t, branch 0 first action a_t, branch i+1 first action {d, a_-i,t}:
#   x_t --first--> x'_{t+1} --pi--> ... x'_{t+Hc};  Q = sum_k gamma^k c' r'_{t+k+1} + gamma^Hc c' V(x'_{t+Hc})
@torch.inference_mode()
def imagine(wm: WorldModel, actor: Actor, h, z, horizon: int, start_avail, default=None):
    """Roll the current joint policy H steps from start states h, z (B, N, .), each action masked by the available
    actions: the real ones `start_avail` (B, N, A) at the replayed start states, then the imagined ones
    (WorldModel.avail). default = (mask (B, N), d): the masked agents play d at the first step instead (their
    pre-squash actions and log-probs stay the sampled ones'; --critic-branch-states).
    Returns (H+1, B, N, .) states, (H, B, N, .) actions, their masks and log-probs, and (H, B) predicted rewards
    r_{t+1} and continuations."""
    hs, zs, acts, us, logps, rewards, conts, avails = [h], [z], [], [], [], [], [], []
    for k in range(horizon):
        avail = start_avail if k == 0 else wm.avail(h, z)
        a, u, logp = actor.sample(torch.cat([h, z], -1), avail)
        if k == 0 and default is not None:
            a = torch.where(default[0][..., None], torch.as_tensor(default[1], device=a.device), a)
        h, z = wm.img_step(h, z, a)
        r, c = wm.reward_cont(h, z)
        hs.append(h), zs.append(z), acts.append(a), us.append(u), logps.append(logp), rewards.append(r), conts.append(c)
        avails.append(avail)
    out = dict(h=hs, z=zs, a=acts, u=us, logp=logps, reward=rewards, cont=conts, avail=avails)
    return {k: torch.stack(v) for k, v in out.items()}


@torch.inference_mode()
def counterfactual_q(wm: WorldModel, actor: Actor, critic: Critic, h, z, first, cf_horizon: int, gamma: float):
    """Q(x_t, first; H_c) of Eq. 9 for the K branches of every start state, as one batched rollout: each branch
    takes its own first joint action, then the current policy. h, z: (B, N, .); first: (B, K, N, A). Returns (B, K).
    All branches of a start state share their random numbers (latent samples, action noise), so a first action that
    changes nothing changes Q by nothing but the float rounding of batched matrix products (about 1e-7)."""
    B, K, N, A = first.shape
    h, z, act = h[:, None].expand(B, K, *h.shape[1:]), z[:, None].expand(B, K, *z.shape[1:]), first  # (B, K, N, .)
    q = torch.zeros(B, K, device=first.device)
    disc = torch.ones_like(q)
    for k in range(max(cf_horizon, 1)):  # H_c = 0: one transition, then the critic alone
        uniform = torch.rand(B, 1, N, wm.groups, device=first.device)  # (B, 1, ...): one per start state
        h, z = wm.img_step(h, z, act, uniform)
        if k < cf_horizon:
            r, c = wm.reward_cont(h, z)
            q, disc = q + disc * r, disc * gamma * c
        if k + 1 < cf_horizon:
            noise, avail_noise = (torch.rand(B, 1, N, A, device=first.device) for _ in range(2))
            act = actor.sample(torch.cat([h, z], -1), wm.avail(h, z, avail_noise), noise)[0]
    return q + disc * critic.value(h, z)


# Every credit rule is a set of K branches per start state and, for each agent i, P pairs of branches (plus, minus)
# with weights: A_i = sum_p w_ip (Q[plus_ip] - Q[minus_ip]). Differences come first, so an agent whose branches
# have equal values gets exactly 0 under every rule.
def credit_advantage(q, plus, minus, weight):
    """q: (B, K) branch values; plus, minus: (N, P) branch indices; weight: (N, P) or (B, N, P). Returns (B, N)."""
    return (weight * (q[:, plus] - q[:, minus])).sum(-1)


def credit_signal_noise(adv, again):
    """Signal and noise of advantages (B, N), from a second estimate `again` of them on the same states with
    independent random numbers: with A = mu(x) + e and A' = mu(x) + e', E[A A'] = E[mu^2] is the power of what the
    state and the actions decide, E[(A - A')^2] / 2 = E[Var e] that of what the rollouts' random numbers add.
    Returns per agent (N,) their root mean squares and their ratio (0 where both are 0)."""
    signal = (adv * again).mean(0).clamp(min=0)
    noise = (adv - again).pow(2).mean(0) / 2
    return signal.sqrt(), noise.sqrt(), signal / noise.clamp(min=1e-12)


def coalition_actions(a, masks, default_action):
    """Eq. 3: joint actions a (B, N, A), coalitions masks (K, N) -> (B, K, N, A), agents outside a coalition play d
    (a scalar or an (A,) vector)."""
    return torch.where(masks[:, :, None], a[:, None], torch.as_tensor(default_action, device=a.device))


def macd_coalitions(n: int):
    """Eq. 9: branch 0 is everybody (a_t), branch i+1 all but agent i ({d, a_-i,t}); A_i = Q_0 - Q_{i+1}."""
    masks = torch.ones(n + 1, n, dtype=torch.bool)
    masks[torch.arange(n) + 1, torch.arange(n)] = False
    return masks, torch.zeros(n, 1, dtype=torch.long), torch.arange(1, n + 1).view(n, 1), torch.ones(n, 1)


def shapley_coalitions(n: int, exact_max: int, samples: int):
    """Eq. 4: A_i = sum over coalitions c without i of |c|! (n - |c| - 1)! / n! (Q(c + i) - Q(c)), exact over all
    2^n coalitions while n <= exact_max. Beyond, the Monte-Carlo estimate: the mean over `samples` random orderings
    of i's marginal contribution to the agents before it, whose expectation is Eq. 4. Coalitions are bit codes."""
    if n <= exact_max:
        size = lambda c: bin(c).count("1")
        pairs = [[(c | 1 << i, c, math.factorial(size(c)) * math.factorial(n - size(c) - 1) / math.factorial(n))
                  for c in range(2 ** n) if not c >> i & 1] for i in range(n)]
    else:
        pairs = [[] for _ in range(n)]
        for _ in range(samples):
            before = 0
            for i in torch.randperm(n).tolist():
                pairs[i].append((before | 1 << i, before, 1 / samples))
                before |= 1 << i
    codes = sorted({c for row in pairs for pair in row for c in pair[:2]})
    index = {c: k for k, c in enumerate(codes)}
    masks = torch.tensor([[bool(c >> j & 1) for j in range(n)] for c in codes])
    plus, minus = ([[index[pair[side]] for pair in row] for row in pairs] for side in (0, 1))
    return masks, torch.tensor(plus), torch.tensor(minus), torch.tensor([[pair[2] for pair in row] for row in pairs])


def coma_actions(a, alternatives):
    """Eq. 2: a (B, N, A), alternatives (B, N, P, A) -> (B, 1 + N P, N, A) first actions: branch 0 is a_t, branch
    1 + i P + p is {alternatives[:, i, p], a_-i,t}; pairs A_i = sum_p w_ip (Q_0 - Q_{1+iP+p}) with sum_p w_ip = 1."""
    B, N, P, _ = alternatives.shape
    rows = a[:, None, None].repeat(1, N, P, 1, 1)  # (B, N, P, N, A)
    idx = torch.arange(N, device=a.device)
    rows[:, idx, :, idx] = alternatives.transpose(0, 1)
    minus = 1 + torch.arange(N * P, device=a.device).view(N, P)
    return torch.cat([a[:, None], rows.flatten(1, 2)], 1), torch.zeros_like(minus), minus


@torch.inference_mode()
def coma_alternatives(actor: Actor, x, a, avail):
    """Discrete Eq. 2, exact: every action j of agent i (B, N, A, A) with weight pi_i(j | x_i); an action predicted
    unavailable has weight 0 and is replaced by the agent's own action, so that it is never rolled out."""
    eye = torch.eye(a.shape[-1], device=a.device)
    return torch.where(avail[..., None], eye, a[:, :, None]), actor.log_probs(x, avail).exp()


# ---------------------------------------------------------------------------------------------------------------
# Losses: actor Eq. 12, critic Eq. 8
# ---------------------------------------------------------------------------------------------------------------
def ppo_actor_loss(logp_new, logp_old, adv, clip_coef: float, weight=1.0):
    """Eq. 12 as a loss to minimise: -E_t[sum_i min(rho_i A_i, clip(rho_i, 1-eps, 1+eps) A_i)], with one ratio
    rho_{i,t} per agent (not their product: Eq. 9 always uses the up-to-date joint policy). Inputs (B, N);
    `weight` (B,) discounts states after a predicted termination."""
    ratio = (logp_new - logp_old).exp()
    surrogate = torch.min(ratio * adv, ratio.clamp(1 - clip_coef, 1 + clip_coef) * adv)
    return -(weight * surrogate.sum(-1)).mean(), ratio


def normalize_advantages(adv, targets, mode: str, eps: float):
    """The advantages (B, N) as Eq. 12 sees them, and the scale they were divided by (see Args.adv_norm)."""
    if mode == "return-range":
        scale = max(1.0, (torch.quantile(targets, 0.95) - torch.quantile(targets, 0.05)).item())
        return adv / scale, scale
    scale = adv.std().item() + eps
    return (adv - (adv.mean(0) if mode == "agent-std" else adv.mean())) / scale, scale


def critic_loss(critic: Critic, h, z, target):
    """Eq. 8: -E_t[ln V(G_t | x_t; psi)] with the twohot symlog head."""
    return critic.twohot.loss(critic.logits(h, z), target)


# ---------------------------------------------------------------------------------------------------------------
# Replay buffer M_env: step t stores o_t, s_t, a_{t-1}, r_t, c_t, first_t, avail_t (Dreamer convention)
# ---------------------------------------------------------------------------------------------------------------
class Replay:
    def __init__(self, capacity: int, n_agents: int, obs_dim: int, act_dim: int, state_dim: int):
        self.capacity, self.size, self.pos = capacity, 0, 0
        self.overwritten = {}  # slot -> its step at the last mark(), for each slot written since
        self.data = {
            "obs": np.zeros((capacity, n_agents, obs_dim), np.float32),
            "state": np.zeros((capacity, state_dim), np.float32),
            "prev_act": np.zeros((capacity, n_agents, act_dim), np.float32),
            "avail": np.zeros((capacity, n_agents, act_dim), np.float32),
            "reward": np.zeros(capacity, np.float32),
            "cont": np.zeros(capacity, np.float32),
            "first": np.zeros(capacity, np.float32),
        }

    def add(self, **step):
        if self.size == self.capacity and self.pos not in self.overwritten:
            self.overwritten[self.pos] = {k: v[self.pos].copy() for k, v in self.data.items()}
        for k, v in step.items():
            self.data[k][self.pos] = v
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, batch: int, length: int, device):
        """batch sequences of `length` consecutive steps as (T, B, ...) tensors, never across the write position."""
        oldest = self.pos if self.size == self.capacity else 0
        starts = (oldest + rng.integers(0, self.size - length + 1, batch)) % self.capacity
        idx = (starts[None, :] + np.arange(length)[:, None]) % self.capacity
        return {k: torch.as_tensor(v[idx], device=device) for k, v in self.data.items()}

    def mark(self) -> tuple[int, int]:
        """The write position and size now, an episode end that a checkpoint may later be taken at: from here on
        the buffer keeps each step it overwrites, so that state_dict can give it back as it is now."""
        self.overwritten = {}
        return self.pos, self.size

    def state_dict(self, pos: int, size: int):
        """The buffer as it was at the last mark(), which returned `pos` and `size`, oldest step first (the steps
        written since are left out, those they overwrote put back). Sampling counts from the oldest step, so a
        reloaded buffer samples the same sequences as the original."""
        start = pos if size == self.capacity else 0
        idx = (start + np.arange(size)) % self.capacity
        state = {k: v[idx] for k, v in self.data.items()}
        for slot, step in self.overwritten.items():
            i = (slot - start) % self.capacity
            if i < size:  # else the slot was empty at the mark
                for k, v in step.items():
                    state[k][i] = v
        return {k: torch.from_numpy(v) for k, v in state.items()}

    def load_state_dict(self, state):
        size = min(len(state["reward"]), self.capacity)  # the newest steps if this buffer is smaller
        for k, v in state.items():
            self.data[k][:size] = v[len(v) - size:].numpy()
        self.size, self.pos = size, size % self.capacity


# ---------------------------------------------------------------------------------------------------------------
# Algorithm 1, one training iteration: model learning phase, then policy learning phase
# ---------------------------------------------------------------------------------------------------------------
class Learner:
    def __init__(self, args: Args, env, device):
        self.args, self.device = args, device
        N, A = env.n_agents, env.act_dim
        self.wm = WorldModel(args, env).to(device)
        self.actor = Actor(args, self.wm.x_dim, N, A).to(device)
        self.critic = Critic(args, self.wm.x_dim, N).to(device)
        self.slow_critic = Critic(args, self.wm.x_dim, N).to(device)
        self.slow_critic.load_state_dict(self.critic.state_dict())
        self.slow_critic.requires_grad_(False)
        self.wm_opt = torch.optim.Adam(self.wm.parameters(), lr=args.model_lr)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=args.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=args.critic_lr)
        self.ent_coef = args.ent_coef
        self.nonfinite = {"model": 0, "actor": 0, "critic": 0}  # skipped updates: in all, and in a row
        self.nonfinite_in_a_row = dict(self.nonfinite)
        self.phase = lambda text: None  # told what runs before every update (Progress.phase, which may raise Stopped)
        # d of Eq. 9: the zero vector (Sec. 3.2), or the one-hot stop / no-op action
        self.default_action = 0.0 if args.default_action == "zero" else torch.eye(A, device=device)[env.noop_action]
        self.noise_draws = 0  # second estimates of the credit so far: each seeds its own random stream
        self.policy_phases = 0  # policy learning phases so far (--actor-warmup)
        self.coma_width = A  # P: alternatives a'_i per agent in Eq. 2, all of agent i's actions

    PARTS = ("wm", "actor", "critic", "slow_critic", "wm_opt", "actor_opt", "critic_opt")

    def state_dict(self):
        counters = {"ent_coef": self.ent_coef, "nonfinite": dict(self.nonfinite),
                    "nonfinite_in_a_row": dict(self.nonfinite_in_a_row), "noise_draws": self.noise_draws,
                    "policy_phases": self.policy_phases}
        return {k: getattr(self, k).state_dict() for k in self.PARTS} | counters

    def load_state_dict(self, state):
        for k in self.PARTS:
            getattr(self, k).load_state_dict(state[k])
        self.ent_coef, self.nonfinite, self.nonfinite_in_a_row = (state[k] for k in ("ent_coef", "nonfinite",
                                                                                     "nonfinite_in_a_row"))
        # checkpoints written before these counters existed: none yet
        self.noise_draws, self.policy_phases = state.get("noise_draws", 0), state.get("policy_phases", 0)

    def step(self, name: str, opt, params, loss):
        """One gradient step; skipped, and counted, when the loss or the gradient norm is not finite. After
        --max-nonfinite skips of one network in a row, raises FloatingPointError."""
        opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(params, self.args.max_grad_norm)
        if torch.isfinite(loss) & torch.isfinite(grad_norm):  # one host synchronisation
            opt.step()
            self.nonfinite_in_a_row[name] = 0
            return
        self.nonfinite[name] += 1
        self.nonfinite_in_a_row[name] += 1
        if self.nonfinite_in_a_row[name] >= self.args.max_nonfinite:
            raise FloatingPointError(f"{self.nonfinite_in_a_row[name]} non-finite {name} updates in a row")

    def rollout_precision(self):
        """--precision for the rollouts that need no gradient (imagination, counterfactual)."""
        return torch.autocast(self.device.type, torch.bfloat16, enabled=self.args.precision == "bf16")

    def train_model(self, replay: Replay, rng):
        """Algorithm 1 lines 6-10."""
        args, logs = self.args, []
        for k in range(args.model_epochs):
            self.phase(f"model update {k + 1}/{args.model_epochs}")
            batch = replay.sample(rng, args.model_batch_size, args.seq_len, self.device)
            total, losses = self.wm.loss(batch, args)
            self.step("model", self.wm_opt, self.wm.parameters(), total)
            values = torch.stack([total, *losses.values()]).tolist()  # read at once: one host synchronisation
            logs.append(dict(zip(["losses/model", *(f"losses/model_{k}" for k in losses)], values)))
        if logs and self.wm.action_maps is not None:  # how much of each agent's action the model keeps
            scale = self.wm.action_maps.detach().flatten(1).norm(dim=1) / math.sqrt(self.wm.action_maps.shape[-1])
            logs[-1] |= {f"model/action_map_agent{i}": v for i, v in enumerate(scale.tolist())}
        return logs

    def imagination_batch(self, replay: Replay, rng):
        """Algorithm 1 lines 13-15: posterior start states from replay, an imagined rollout, Eq. 8 targets.
        Returns the H * B imagined states (flattened) with their actions, old log-probs, targets and weights."""
        args = self.args
        with torch.inference_mode(), self.rollout_precision():
            batch = replay.sample(rng, args.imag_batch_size, args.seq_len, self.device)
            h0, z0 = self.wm.observe(batch["obs"], batch["prev_act"], batch["first"])[:2]
            h0, z0, start_avail = h0.flatten(0, 1), z0.flatten(0, 1), batch["avail"].flatten(0, 1) > 0
            rollouts = [imagine(self.wm, self.actor, h0, z0, args.imag_horizon, start_avail)]
            if args.critic_branch_states:  # one agent of each start state plays d first, as in a branch of Eq. 9
                agent = F.one_hot(torch.randint(0, h0.shape[1], h0.shape[:1], device=self.device), h0.shape[1]).bool()
                rollouts.append(imagine(self.wm, self.actor, h0, z0, args.imag_horizon, start_avail,
                                        (agent, self.default_action)))
            for traj in rollouts:
                values = self.slow_critic.value(traj["h"][1:], traj["z"][1:])
                traj["target"] = lambda_return(traj["reward"], args.gamma * traj["cont"], values, args.gae_lambda)
                traj["weight"] = imagination_weights(batch["cont"].flatten(0, 1), traj["cont"])
        H = args.imag_horizon  # x_H only bootstraps; (H, B, ...) -> (H*B, ...), cloned out of inference mode
        out = {k: rollouts[0][k][:H].flatten(0, 1) for k in ("h", "z", "a", "u", "logp", "target", "weight", "avail")}
        if args.critic_branch_states:  # the critic's states after d, with their targets and weights
            out |= {f"branch_{k}": rollouts[1][k][:H].flatten(0, 1) for k in ("h", "z", "target", "weight")}
        return {k: (v.float() if v.is_floating_point() else v).clone() for k, v in out.items()}  # fp32 for the updates

    def advantages(self, d, stage: str = "credit"):
        """Algorithm 1 line 17: the --credit rule's advantages (H*B, N) for every imagined state with the up-to-date
        policy, as batched branch rollouts of at most cf_batch_size; also returns the number of branch rollouts."""
        args, N = self.args, d["a"].shape[1]
        if args.credit == "rmco":  # MACD-RMCO: the conventional PPO advantage G_t - V(x_t), the same for every agent
            with torch.inference_mode():
                adv = d["target"] - self.slow_critic.value(d["h"], d["z"])
            return adv[:, None].expand(-1, N).clone(), 0
        if args.credit == "coma":
            coalitions, branches = None, 1 + N * self.coma_width
        else:
            coalitions = macd_coalitions(N) if args.credit == "macd" else shapley_coalitions(
                N, args.shapley_exact_max, args.shapley_samples)
            coalitions = [t.to(self.device) for t in coalitions]
            branches = len(coalitions[0])
        out, chunk = [], max(1, args.cf_batch_size // branches)
        for k, (h, z, a, avail) in enumerate(zip(*(d[key].split(chunk) for key in ("h", "z", "a", "avail")))):
            self.phase(f"{stage}, chunk {k + 1}/{math.ceil(len(d['a']) / chunk)}")
            if coalitions is None:  # Eq. 2
                alternatives, weight = coma_alternatives(self.actor, torch.cat([h, z], -1), a, avail)
                first, plus, minus = coma_actions(a, alternatives)
            else:  # Eq. 9 or Eq. 4
                masks, plus, minus, weight = coalitions
                first = coalition_actions(a, masks, self.default_action)
            with self.rollout_precision():
                critic = self.slow_critic if args.cf_critic == "slow" else self.critic
                q = counterfactual_q(self.wm, self.actor, critic, h, z, first, args.cf_horizon, args.gamma)
            out.append(credit_advantage(q, plus, minus, weight))
        return torch.cat(out).clone(), len(d["a"]) * branches

    def advantages_apart(self, d, stage: str, key: list):
        """advantages(d) with random numbers of a stream of their own, seeded from --seed and `key`; the run's stream
        is put back as it was, so the run is the same with or without this call."""
        with torch.random.fork_rng(devices=[torch.cuda.current_device()] if self.device.type == "cuda" else []):
            torch.manual_seed(int(np.random.SeedSequence([self.args.seed, *key]).generate_state(1)[0]))
            return self.advantages(d, stage)[0]

    def credit_noise(self, d, adv, stage: str):
        """The credit/ figures of the advantages `adv` (H*B, N) that the PPO epochs use: on --credit-noise-states of
        the imagined states, evenly spaced, the --credit rule once more apart (the stream's key: a counter), then
        credit_signal_noise."""
        idx = torch.linspace(0, len(adv) - 1, min(self.args.credit_noise_states, len(adv)), device=adv.device).long()
        again = self.advantages_apart({k: v[idx] for k, v in d.items()}, f"{stage}: credit noise", [self.noise_draws])
        self.noise_draws += 1
        signal, noise, snr = credit_signal_noise(adv[idx], again)
        return ({f"credit/signal_agent{i}": v.item() for i, v in enumerate(signal)}
                | {f"credit/noise_agent{i}": v.item() for i, v in enumerate(noise)}
                | {f"credit/snr_agent{i}": v.item() for i, v in enumerate(snr)})

    def step_credit(self, h, z, a, t: int, avail):
        """The --credit rule's A_i at step t of a real episode, from its state x_t (h, z: (1, N, .)) and action a_t
        (1, N, A), for the video: --video-credit-draws estimates computed apart (the stream's key: t, and 1 so that it
        is never a credit-noise stream's). Returns their mean and std (N,) each."""
        k = self.args.video_credit_draws
        d = {key: v.expand(k, -1, -1) for key, v in (("h", h), ("z", z), ("a", a), ("avail", avail))}
        adv = self.advantages_apart(d, f"video credit, step {t}", [t, 1])
        return adv.mean(0), adv.std(0) if k > 1 else torch.zeros_like(adv[0])

    def ppo_update(self, d, adv, mb):
        """Algorithm 1 lines 18-19 on one minibatch: actor by Eq. 12 plus the entropy bonus, critic by Eq. 8; with adv
        None (--actor-warmup), the critic alone."""
        args, logs = self.args, {}
        if adv is not None:
            logp, entropy = self.actor.log_prob_entropy(torch.cat([d["h"][mb], d["z"][mb]], -1), d["u"][mb],
                                                        d["avail"][mb])
            pg_loss, ratio = ppo_actor_loss(logp, d["logp"][mb], adv[mb], args.clip_coef, d["weight"][mb])
            ent = (d["weight"][mb, None] * entropy).sum(-1).mean()
            self.step("actor", self.actor_opt, self.actor.parameters(), pg_loss - self.ent_coef * ent)
            self.ent_coef *= args.ent_decay
            logs = {"losses/actor": pg_loss.item(), "losses/entropy": ent.item(),
                    "losses/clipfrac": ((ratio - 1).abs() > args.clip_coef).float().mean().item()}
        parts = ["", "branch_"] if "branch_h" in d else [""]  # --critic-branch-states: V also after d
        h, z, target, weight = (torch.cat([d[p + k][mb] for p in parts]) for k in ("h", "z", "target", "weight"))
        v_loss = (weight * critic_loss(self.critic, h, z, target)).mean()
        self.step("critic", self.critic_opt, self.critic.parameters(), v_loss)
        with torch.no_grad():  # slow target critic (authors' code: EMA fraction 0.02)
            for p, sp in zip(self.critic.parameters(), self.slow_critic.parameters()):
                sp.lerp_(p, args.critic_ema)
        return logs | {"losses/critic": v_loss.item()}

    def train_policy(self, replay: Replay, rng, times: dict):
        """Algorithm 1 lines 12-21 (the critic alone in the first --actor-warmup phases)."""
        args, logs, rollouts = self.args, [], 0
        warm, self.policy_phases = self.policy_phases < args.actor_warmup, self.policy_phases + 1
        for epoch in range(args.imag_epochs):
            self.phase(f"imagination {epoch + 1}/{args.imag_epochs}")
            with timed(times, "imagination"):
                d = self.imagination_batch(replay, rng)
            for ppo_epoch in range(args.ppo_epochs):
                stage = f"imagination {epoch + 1}/{args.imag_epochs}, PPO epoch {ppo_epoch + 1}/{args.ppo_epochs}"
                if not warm and (ppo_epoch == 0 or args.cf_every == "ppo-epoch"):
                    with timed(times, "counterfactual"):
                        adv, n = self.advantages(d, f"{stage}: credit")
                    rollouts += n
                    logs.append({f"credit/abs_adv_agent{i}": v.item() for i, v in enumerate(adv.abs().mean(0))}
                                | {f"credit/adv_agent{i}": v.item() for i, v in enumerate(adv.mean(0))}
                                | {"charts/imag_target": d["target"].mean().item(), "charts/adv_std": adv.std().item()})
                    if ppo_epoch == 0 and args.credit_noise_states and args.credit != "rmco":  # RMCO: no rollouts
                        with timed(times, "credit_noise"):
                            logs[-1] |= self.credit_noise(d, adv, stage)
                    adv, scale = normalize_advantages(adv, d["target"], args.adv_norm, args.adv_eps)
                    logs[-1]["charts/adv_scale"] = scale
                with timed(times, "ppo"):
                    minibatches = torch.randperm(len(d["a"]), device=self.device).split(args.ppo_minibatch_size)
                    for k, mb in enumerate(minibatches):
                        self.phase(f"{stage}: PPO update {k + 1}/{len(minibatches)}")
                        logs.append(self.ppo_update(d, None if warm else adv, mb))
        counts = {f"{k}/nonfinite_updates": n for k, n in self.nonfinite.items()}
        return logs + [{"credit/branch_rollouts": rollouts} | counts]


# ---------------------------------------------------------------------------------------------------------------
# Acting in the real environment (decentralized execution) and evaluation
# ---------------------------------------------------------------------------------------------------------------
@torch.inference_mode()
def policy_step(wm: WorldModel, actor: Actor, h, z, obs, prev_act, first: float, avail, greedy: bool = False):
    """Posterior filter on the new observation o_t, then a_{i,t} ~ pi_i(. | x_{i,t}) among the available actions
    (the likeliest when greedy). Returns the one-hot actions (N, A)."""
    device = h.device
    h, z = wm.obs_step(h, z, torch.as_tensor(prev_act, device=device)[None],
                       wm.embed(torch.as_tensor(obs, device=device)[None]), torch.tensor([first], device=device))[:2]
    x, avail = torch.cat([h, z], -1), torch.as_tensor(avail, device=device)[None] > 0
    action = actor.greedy(x, avail) if greedy else actor.sample(x, avail)[0]
    return h, z, action[0].cpu().numpy()


def run_episode(env, wm: WorldModel, actor: Actor, device, greedy: bool, max_steps: int | None = None,
                video: str | None = None, credit=None):
    """One episode of the joint policy (its first max_steps steps at most), as arrays in the replay's layout:
    step t holds o_t, s_t, a_{t-1} (one-hot), r_t, first_t; and whether the battle was won. With `video` (a path
    without extension), also recorded there, and with `credit` (Learner.step_credit) every agent's credit beside
    each frame (overlay_credit)."""
    credits = []
    if video:
        env.start_recording()
    obs, state, avail = env.reset()
    h, z = wm.initial(1, device)
    prev_act, first, done, won = np.zeros((env.n_agents, env.act_dim), np.float32), 1.0, False, False
    ep = dict(obs=[obs], state=[state], prev_act=[prev_act], reward=[0.0], first=[1.0])
    while not done and len(ep["obs"]) <= (max_steps or math.inf):
        h, z, prev_act = policy_step(wm, actor, h, z, obs, prev_act, first, avail, greedy)
        if video and credit:  # avail: the actions available at o_t, where prev_act was chosen
            credits.append(credit(h, z, torch.as_tensor(prev_act, device=device)[None], len(credits),
                                  torch.as_tensor(avail, device=device)[None] > 0))
        obs, state, avail, reward, terminated, truncated, won = env.step(prev_act.argmax(-1))
        first, done = 0.0, terminated or truncated
        for k, v in zip(ep, (obs, state, prev_act, reward, first)):
            ep[k].append(v)
    if video:
        path = env.save_recording(video)
        if credits:
            overlay_credit(path, *(torch.stack(c).cpu().numpy() for c in zip(*credits)))
    return {k: np.asarray(v, np.float32) for k, v in ep.items()} | {"won": float(won),
                                                                    "reference": env.reference_returns()}


def evaluate(env, wm: WorldModel, actor: Actor, episodes: int, device, video: str | None = None,
             phase=lambda text: None, credit=None):
    """`episodes` battles of a separate environment with sampled actions (eval/...: Table 1's measure, since the
    authors' controller samples its actions in every battle, REFERENCE.md section 2), then as many with greedy ones
    (eval/greedy_...): team return, length, and the win rate of battles, or where the task knows its answers (it
    has no battles), the normalised return (0 = random actions, 1 = optimum). With `video`, the first sampled battle
    is recorded there, with `credit` beside it (run_episode). `phase` is told of every battle (Progress.phase)."""
    out = {}
    for prefix, greedy in (("eval/", False), ("eval/greedy_", True)):
        eps = []
        for e in range(episodes):
            phase(f"evaluation battle {e + 1 + greedy * episodes}/{2 * episodes}")
            eps.append(run_episode(env, wm, actor, device, greedy, video=None if greedy or e else video, credit=credit))
        returns = [ep["reward"].sum() for ep in eps]
        out |= {f"{prefix}episodic_return": float(np.mean(returns)),
                f"{prefix}episodic_length": float(np.mean([len(ep["obs"]) - 1 for ep in eps]))}
        if eps[0]["reference"] is None:
            out[f"{prefix}win_rate"] = float(np.mean([ep["won"] for ep in eps]))
        else:
            out[f"{prefix}normalized_return"] = normalized_return(returns, [ep["reference"] for ep in eps])
    return out


@torch.inference_mode()
def state_error(env, wm: WorldModel, actor: Actor, args: Args, rng, device):
    """Fig. 5b: in each of state_error_episodes real episodes of the current policy, from a random t0 the posterior
    over the `context` real steps t0-context..t0-1, then the prior rolled with the real actions a_{t0-1}, a_t0, ...:
    the squared error of the predicted global state (mean over its entries) k = 1..horizon steps after the last
    posterior. Returns the errors (episodes, horizon), NaN where an episode ended earlier, and the variance of the
    scored true states (mean over the entries), which normalises them: a policy that runs faster visits larger
    velocities, and its raw errors grow with them."""
    context, horizon = args.state_error_context, args.state_error_horizon
    errors, targets = np.full((args.state_error_episodes, horizon), np.nan), []
    for e in range(args.state_error_episodes):
        t0 = int(rng.integers(context, max(context, env.max_steps - horizon + 1) + 1))
        ep = run_episode(env, wm, actor, device, greedy=False, max_steps=t0 + horizon - 1)
        steps = len(ep["obs"]) - 1
        if steps < t0 + horizon - 1:  # the episode ended earlier: a start within it instead
            t0 = int(rng.integers(context, max(context, steps - horizon + 1) + 1))
        if steps < t0:  # shorter than the context: no prediction to score
            continue
        ep = {k: torch.as_tensor(ep[k], device=device)[:, None] for k in ("obs", "state", "prev_act", "first")}
        h, z = (x[-1] for x in wm.observe(ep["obs"][t0 - context:t0], ep["prev_act"][t0 - context:t0],
                                          ep["first"][t0 - context:t0])[:2])
        for k in range(min(horizon, len(ep["obs"]) - t0)):  # a_{t0+k-1} -> x_{t0+k}, k + 1 steps after x_{t0-1}
            h, z = wm.img_step(h, z, ep["prev_act"][t0 + k])
            errors[e, k] = (wm.predict_state(h, z) - ep["state"][t0 + k]).pow(2).mean().item()
            targets.append(ep["state"][t0 + k, 0].cpu().numpy())
    return errors, float(np.var(targets, 0).mean()) if targets else float("nan")


def write_state_error(run_dir: str, errors, state_var: float, label: str):
    """Fig. 5b's curve: mean and 95% confidence interval over episodes of the error at each horizon, as
    state_error.csv and state_error.png; nmse = mse / state_var (1 - R^2 of the scored states: 1 = no better
    than predicting their mean)."""
    n = (~np.isnan(errors)).sum(0)
    mean, ci = np.nanmean(errors, 0), 1.96 * np.nanstd(errors, 0) / np.sqrt(np.maximum(n, 1))
    with open(os.path.join(run_dir, "state_error.csv"), "w") as f:
        f.write("horizon,mse,ci95,episodes,nmse,nmse_ci95\n")
        f.writelines(f"{k + 1},{mean[k]:.6g},{ci[k]:.6g},{n[k]},{mean[k] / state_var:.6g},{ci[k] / state_var:.6g}\n"
                     for k in range(len(mean)))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.errorbar(np.arange(1, len(mean) + 1), mean, yerr=ci, capsize=2, label=label)
    ax.set(xlabel="imagination horizon", ylabel="global-state MSE", title="Fig. 5b")
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(run_dir, "state_error.png"), dpi=120)
    plt.close(fig)


CREDIT_PANEL = 240  # pixels of the credit panel right of each video frame


def credit_panel(height: int, credit, noise, scale: float):
    """The panel (height, CREDIT_PANEL, 3) beside a video frame: per agent a bar of its credit A_i from the zero line
    (blue above 0, red below; credit / scale of the half width), a grey line over its noise band +- one std, and
    the numbers."""
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (CREDIT_PANEL, height), "white")
    draw = ImageDraw.Draw(img)
    mid, half, row = CREDIT_PANEL // 2, CREDIT_PANEL // 2 - 10, height / (len(credit) + 1)
    draw.text((5, 2), "credit A_i (Eq. 9) +- noise", fill="black")
    x = lambda v: mid + round(float(np.clip(v / scale, -1, 1)) * half)
    for i, (a, s) in enumerate(zip(credit, noise)):
        y = int(row * (i + 0.7))
        draw.line([mid, y - 3, mid, y + 11], fill="black")  # the zero line
        draw.rectangle([min(mid, x(a)), y, max(mid, x(a)), y + 8], fill=(0, 0, 255) if a >= 0 else (255, 0, 0))
        draw.line([x(a - s), y + 11, x(a + s), y + 11], fill=(128, 128, 128), width=2)
        draw.text((5, y + 14), f"agent {i}: {a:+.3g} +- {s:.2g}", fill="black")
    return np.asarray(img)


def overlay_credit(path: str, credit, noise):
    """Rewrite the video at `path` (mp4 or gif) with credit_panel beside each frame: frame t, the state where a_t is
    chosen, shows step t's credit (T, N) and noise (T, N); later frames an empty panel. The numbers go to
    path.credit.csv (step, agent, credit, noise). One scale for the whole episode: bars compare across frames."""
    import imageio.v2 as imageio

    with open(path + ".credit.csv", "w") as f:
        f.write("step,agent,credit,noise\n")
        f.writelines(f"{t},{i},{credit[t, i]:.6g},{noise[t, i]:.6g}\n" for t in range(len(credit))
                     for i in range(credit.shape[1]))
    with imageio.get_reader(path) as reader:
        meta, frames = reader.get_meta_data(), [frame[..., :3] for frame in reader]
    scale = max(float(np.abs(credit).max() + noise.max()), 1e-8)
    empty = np.zeros_like(credit[0])
    frames = [np.concatenate([frame, credit_panel(frame.shape[0], *((credit[t], noise[t]) if t < len(credit)
                                                                    else (empty, empty)), scale)], 1)
              for t, frame in enumerate(frames)]
    timing = {"fps": meta["fps"], "macro_block_size": 1} if path.endswith(".mp4") else {"duration": meta["duration"],
                                                                                         "loop": 0}
    imageio.mimwrite(path, frames, **timing)


@contextmanager
def timed(totals: dict, name: str):
    """Adds the seconds spent inside the block to totals[name]."""
    t0 = time.perf_counter()
    yield
    totals[name] = totals.get(name, 0.0) + time.perf_counter() - t0


def mean_logs(logs):
    """Mean of every key over a list of metric dicts (keys may differ between dicts)."""
    keys = dict.fromkeys(k for d in logs for k in d)
    return {k: float(np.mean([d[k] for d in logs if k in d])) for k in keys}


# ---------------------------------------------------------------------------------------------------------------
# The progress display, and stopping: a first SIGINT or SIGTERM stops the run between two updates
# ---------------------------------------------------------------------------------------------------------------
class Stopped(Exception):
    """Raised by Progress.phase between two updates once a first SIGINT or SIGTERM asked the run to stop."""


def work_left(args: Args, global_step: int, episode_length: float):
    """Env steps, training iterations and evaluations still to come after global_step, an episode end: training
    at episode ends from --learning-starts on (every --train-every steps, or every episode) but not after the
    last one, an evaluation for each multiple of --eval-interval (at the first episode end after it, or at
    the run's end)."""
    total = args.total_timesteps
    if args.train_every:  # a training in each window of --train-every steps from the one holding --learning-starts
        every = args.train_every  # on, never in window 0 (a run counts itself trained at step 0)
        first = global_step // every + 1 if global_step >= args.learning_starts else args.learning_starts // every
        iterations = (total - 1) // every - max(first, 1) + 1
    else:
        iterations = math.ceil((total - max(global_step, args.learning_starts - 1)) / episode_length) - 1
    evals = total // args.eval_interval - global_step // args.eval_interval if args.eval_interval else 0
    return total - global_step, max(0, iterations), max(0, evals)


class Progress:
    """The env-step bar with, beside it, the phase that runs (model update 37/100, ...) and an ETA that counts the
    measured seconds per env step, per training iteration and per evaluation. It owns SIGINT and SIGTERM: after a
    first one, `stop` is set and phase() raises Stopped; a second leaves at once (the checkpoint on disk is intact,
    since checkpoints are written atomically)."""

    def __init__(self, args: Args, global_step: int):
        from tqdm import tqdm

        self.args, self.stop, self.fields, self.shown = args, [], {}, 0.0
        self.bar = tqdm(total=args.total_timesteps, initial=global_step, unit="step", dynamic_ncols=True,
                        mininterval=1.0, bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")
        self.start, self.start_step = time.perf_counter(), global_step
        self.seconds = {"train": [0.0, 0], "eval": [0.0, 0]}  # this launch: seconds in all, and how many
        signal.signal(signal.SIGINT, self.on_signal)
        signal.signal(signal.SIGTERM, self.on_signal)

    def on_signal(self, signum, frame):
        if self.stop:
            os._exit(128 + signum)
        self.stop.append(signum)
        keep = ", with the checkpoint of the last episode end," if self.args.save_model else ""
        self.bar.write(f"{signal.Signals(signum).name}: stopping at the next update{keep} (once more to stop at "
                       "once, without a checkpoint)", file=sys.stderr)

    @contextmanager
    def timed(self, kind: str):
        """Times a training iteration ("train") or an evaluation ("eval") for the ETA."""
        t0 = time.perf_counter()
        yield
        self.seconds[kind][0] += time.perf_counter() - t0
        self.seconds[kind][1] += 1
        self.show("")

    def eta(self, global_step: int, episode_length: float):
        """Seconds left, and whether that is a lower bound (no training iteration timed yet in this launch)."""
        steps, iterations, evals = work_left(self.args, global_step, episode_length)
        (train_s, trained), (eval_s, evaluated) = self.seconds["train"], self.seconds["eval"]
        env_steps = max(1, global_step - self.start_step)
        per_step = (time.perf_counter() - self.start - train_s - eval_s) / env_steps
        seconds = steps * per_step + iterations * train_s / max(1, trained) + evals * eval_s / max(1, evaluated)
        return seconds, iterations > 0 and not trained

    def episode(self, global_step: int, episode_length: float, **fields):
        """After an episode: its figures and the ETA beside the bar."""
        seconds, lower_bound = self.eta(global_step, episode_length)
        self.fields = fields | {"eta": self.bar.format_interval(seconds) + (" + training" if lower_bound else "")}
        self.show("")

    def phase(self, text: str):
        """Show what runs now (at most twice a second); raise Stopped once a stop was asked for."""
        if self.stop:
            raise Stopped
        if time.perf_counter() - self.shown > 0.5:
            self.show(text)

    def show(self, text: str):
        self.shown = time.perf_counter()
        parts = [f"{k} {v}" for k, v in self.fields.items()] + ([text] if text else [])
        self.bar.set_postfix_str(", ".join(parts))


# ---------------------------------------------------------------------------------------------------------------
# Checkpoints: plain data only (tensors, numbers, strings), read with torch.load(weights_only=True), written atomically
# ---------------------------------------------------------------------------------------------------------------
MUST_MATCH = ["map_name", "backend", "world_model", "hidden_dim", "deter_dim", "stoch_groups",
              "stoch_classes", "gru", "mlp_layers", "comm_layers", "pred_layers", "critic_layers", "heads", "ff_dim",
              "twohot_bins", "model_agent_id"]


def rng_states(rng, envs) -> dict:
    """Every random generator of the run: Python, numpy (global and the run's own), torch, the environments."""
    np_state = np.random.get_state(legacy=False)
    np_state["state"] = {"key": np_state["state"]["key"].tolist(), "pos": np_state["state"]["pos"]}
    return {"python": random.getstate(), "numpy": np_state, "rng": rng.bit_generator.state,
            "torch": torch.get_rng_state(), "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            "envs": [env.rng_state() for env in envs]}


def set_rng_states(states: dict, rng, envs):
    random.setstate(states["python"])
    np_state = states["numpy"]
    key = np.array(np_state["state"]["key"], np.uint32)
    np.random.set_state(np_state | {"state": np_state["state"] | {"key": key}})
    rng.bit_generator.state = states["rng"]
    torch.set_rng_state(states["torch"])
    if states["cuda"] and torch.cuda.is_available():  # a run resumed on another machine keeps its CPU streams
        torch.cuda.set_rng_state_all(states["cuda"])
    for env, state in zip(envs, states["envs"]):
        env.set_rng_state(state)


def save_checkpoint(run_dir: str, checkpoint: dict):
    """Write run_dir/checkpoint.pt atomically: a temporary file, flushed to disk, then renamed over the old one."""
    path = os.path.join(run_dir, "checkpoint.pt")
    with open(path + ".tmp", "wb") as f:
        torch.save(checkpoint, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(path + ".tmp", path)


def load_checkpoint(run_dir: str, args: Args) -> dict:
    """run_dir/checkpoint.pt as data (never code); ValueError, one line, if it is missing, unreadable or made for
    another environment or network size than `args`."""
    path = os.path.join(run_dir, "checkpoint.pt")
    if not os.path.isfile(path):
        raise ValueError(f"{path} does not exist (checkpoints are written with --save-model)")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
        saved = checkpoint["args"]
    except Exception as e:  # truncated zip, garbage, a pickle of code objects: torch raises many kinds
        raise ValueError(f"{path} is corrupt, truncated or more than plain data ({type(e).__name__}); it cannot be "
                         "loaded") from None
    for name in MUST_MATCH:
        if saved.get(name, getattr(args, name)) != getattr(args, name):  # a flag newer than the checkpoint: default
            raise ValueError(f"{path} was saved with --{name.replace('_', '-')} {saved[name]}, but this run has "
                             f"{getattr(args, name)}")
    return checkpoint


def saved_args(run_dir: str) -> Args:
    """The settings of the run in run_dir (its args.json), as the defaults of a resumed run."""
    try:
        with open(os.path.join(run_dir, "args.json")) as f:
            return Args(**{k: v for k, v in json.load(f).items() if k not in ("device", "launches")})
    except (OSError, ValueError, TypeError) as e:
        raise ValueError(f"--resume {run_dir}: no readable args.json of this script there "
                         f"({type(e).__name__})") from None


def code_version(device: torch.device) -> dict:
    """What this launch runs: the git commit of the script's checkout and whether its tracked files differ from it
    (outside a checkout, e.g. a Ray worker's copy, what benchmark.py passes in MACD_COMMIT and MACD_DIRTY; None if
    neither), torch's thread count and the hardware: the CPU with the instruction set torch's kernels use, and the
    GPU where it trains on one (a run retraces itself only at the same thread count on the same kind of CPU or GPU,
    and its time per iteration is a figure of that hardware)."""
    def git(*cmd):
        try:
            out = subprocess.run(["git", *cmd], cwd=os.path.dirname(os.path.abspath(__file__)), capture_output=True,
                                 text=True, timeout=30)
            return out.stdout.strip() if out.returncode == 0 else None
        except (OSError, subprocess.SubprocessError):
            return None
    commit = git("rev-parse", "HEAD")
    if commit is None:
        commit, dirty = os.environ.get("MACD_COMMIT"), os.environ.get("MACD_DIRTY")
        dirty = None if dirty is None else dirty == "1"
    else:
        status = git("status", "--porcelain", "--untracked-files=no")
        dirty = None if status is None else status != ""
    try:  # Linux: the first processor's name, family and model (a virtual machine's name alone may be "AMD EPYC")
        with open("/proc/cpuinfo") as f:
            info = dict(line.split(":", 1) for line in f.read().split("\n\n")[0].splitlines() if ":" in line)
        info = {k.strip(): v.strip() for k, v in info.items()}
        cpu = info.get("model name", platform.machine()) + "".join(
            f", {k} {info[k]}" for k in ("cpu family", "model") if k in info)
    except OSError:
        cpu = platform.processor() or platform.machine()
    cpu += f", torch {torch.backends.cpu.get_cpu_capability()}"
    gpu = torch.cuda.get_device_name(device) if device.type == "cuda" else None
    return {"commit": commit, "dirty": dirty, "threads": torch.get_num_threads(), "cpu": cpu, "gpu": gpu,
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def write_json(path: str, obj):
    with open(path + ".tmp", "w") as f:
        json.dump(obj, f, indent=2)
    os.replace(path + ".tmp", path)


if __name__ == "__main__":
    args = tyro.cli(Args)
    try:
        if args.resume:  # the run's own settings are the defaults; flags given now override them
            args = tyro.cli(Args, default=saved_args(args.resume))
        check_args(args)
        checkpoint = load_checkpoint(args.resume, args) if args.resume else None
        env = make_env(args.map_name, args.backend, args.seed)  # SMAX: its JAX key comes from the seed
        eval_env = make_env(args.map_name, args.backend, args.seed + 10_000)
    except ValueError as e:
        sys.exit(f"error: {e}")

    # seeding: Python, numpy, torch and the environments; a resumed run then restores every generator's state
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    if args.torch_deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # cuBLAS refuses deterministic mode without it
    torch.use_deterministic_algorithms(args.torch_deterministic)
    rng = np.random.default_rng(args.seed)
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")

    learner = Learner(args, env, device)
    wm, actor = learner.wm, learner.actor
    replay = Replay(min(args.buffer_size, args.total_timesteps), env.n_agents, env.obs_dim, env.act_dim, env.state_dim)
    # won: the last battles
    counters = {"global_step": 0, "last_eval": 0, "last_checkpoint": 0, "last_train": 0, "won": []}
    if checkpoint:
        try:
            learner.load_state_dict(checkpoint["learner"])
            replay.load_state_dict(checkpoint["replay"])
            set_rng_states(checkpoint["rng"], rng, [env, eval_env])
            counters |= checkpoint["counters"]
        except (KeyError, RuntimeError, ValueError, TypeError, IndexError) as e:
            sys.exit(f"error: {args.resume}/checkpoint.pt does not fit this run: {type(e).__name__} "
                     f"{(str(e).strip().splitlines() or [''])[0][:200]}")

    if args.resume:
        run_dir = args.resume
        run_name = os.path.basename(os.path.normpath(run_dir))
    else:
        run_name = f"{args.map_name}__{args.exp_name}__{args.seed}__{int(time.time())}"
        run_dir = os.path.join(args.runs_dir, run_name)
        os.makedirs(run_dir)
    with open(os.path.join(run_dir, "command.txt"), "a") as f:  # one line per launch: resumes are appended
        f.write(shlex.join([sys.executable] + sys.argv) + "\n")

    # the credit beside the video's frames; RMCO's advantage needs imagined returns, which a real step lacks
    video_credit = learner.step_credit if args.capture_video and args.credit != "rmco" else None

    def video_path(name):
        os.makedirs(os.path.join(run_dir, "videos"), exist_ok=True)
        return os.path.join(run_dir, "videos", name)

    if args.eval_only:
        step = counters["global_step"]
        video = video_path(f"eval_only_{step}") if args.capture_video else None
        result = {"global_step": step} | evaluate(eval_env, wm, actor, args.eval_episodes, device, video,
                                                  credit=video_credit)
        with open(os.path.join(run_dir, "eval_only.jsonl"), "a") as f:
            f.write(json.dumps(result) + "\n")
        print(json.dumps(result))
        if args.state_error_episodes:
            write_state_error(run_dir, *state_error(eval_env, wm, actor, args, rng, device), args.world_model.upper())
        env.close()
        eval_env.close()
        sys.exit(0)

    print(f"device: {device}")
    launches = []  # the code of every launch: a resumed run keeps its earlier launches
    if args.resume:
        with open(os.path.join(run_dir, "args.json")) as f:
            launches = json.load(f).get("launches", [])
    write_json(os.path.join(run_dir, "args.json"),
               asdict(args) | {"device": str(device), "launches": launches + [code_version(device)]})
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, config=asdict(args), name=run_name,
                   id=re.sub(r"[^\w-]", "-", run_name), resume="allow")
    metrics_file = open(os.path.join(run_dir, "metrics.jsonl"), "a")  # appended, never truncated

    def log(global_step, metrics):
        metrics_file.write(json.dumps({"global_step": global_step} | metrics) + "\n")
        metrics_file.flush()
        if args.track:
            wandb.log(metrics, step=global_step)

    def boundary(episode_end_work: bool = False):
        """The run at an episode end, before the next reset: all that is needed to redo what follows exactly (the
        networks do not change within an episode). episode_end_work: taken before that episode end's training and
        evaluation, which a run resumed from it redoes."""
        return {"rng": rng_states(rng, [env, eval_env]), "replay": replay.mark(),
                "counters": copy.deepcopy(counters), "episode_end_work": episode_end_work}

    def save(at):
        save_checkpoint(run_dir, {"args": asdict(args), "learner": at.get("learner") or learner.state_dict(),
                                  "rng": at["rng"], "replay": replay.state_dict(*at["replay"]),
                                  "counters": at["counters"], "episode_end_work": at["episode_end_work"]})

    def evaluation_due():
        """At the first episode end after every multiple of --eval-interval, and at --total-timesteps when the run
        ends inside an episode (its final policy: the networks do not change within an episode)."""
        every = args.eval_interval
        return every and global_step // every > counters["last_eval"] // every

    def evaluation():
        """Evaluates the policy now; returns its logs and its video's path (None without --capture-video)."""
        counters["last_eval"] = global_step
        video = video_path(f"eval_{global_step}") if args.capture_video else None
        with progress.timed("eval"):
            return evaluate(eval_env, wm, actor, args.eval_episodes, device, video, progress.phase,
                            video_credit), video

    def log_video(video):
        if video and args.track:
            wandb.log({"eval/video": wandb.Video(glob.glob(video + ".*")[0])}, step=global_step)

    def close():
        progress.bar.close()
        env.close()
        eval_env.close()
        metrics_file.close()
        if args.track:
            wandb.finish()

    global_step = counters["global_step"]
    progress = Progress(args, global_step)  # from here on, SIGINT and SIGTERM stop the run (Progress.on_signal)
    learner.phase = progress.phase
    at_boundary = boundary()
    saved = at_boundary if checkpoint else None  # what checkpoint.pt holds
    redo_episode_end = bool(checkpoint and checkpoint.get("episode_end_work"))  # stopped during its training
    while not progress.stop:
        if not redo_episode_end:
            if global_step >= args.total_timesteps:
                break
            obs, state, avail = env.reset()  # Algorithm 1, line 2: an episode in the real environment
            prev_act = np.zeros((env.n_agents, env.act_dim), np.float32)
            replay.add(obs=obs, state=state, prev_act=prev_act, reward=0.0, cont=1.0, first=1.0, avail=avail)
            h, z = wm.initial(1, device)
            first, done, ep_return, ep_len = 1.0, False, 0.0, 0
            while not done and global_step < args.total_timesteps and not progress.stop:
                global_step += 1
                h, z, action = policy_step(wm, actor, h, z, obs, prev_act, first, avail)
                if global_step <= args.learning_starts:  # uniform among the available actions
                    action = np.eye(env.act_dim, dtype=np.float32)[[rng.choice(np.flatnonzero(row)) for row in avail]]
                obs, state, avail, reward, terminated, truncated, won = env.step(action.argmax(-1))
                ep_return, ep_len, prev_act, first = ep_return + reward, ep_len + 1, action, 0.0
                done = terminated or truncated
                replay.add(obs=obs, state=state, prev_act=action, reward=reward * args.reward_scale,
                           cont=float(not terminated), first=0.0, avail=avail)
                progress.bar.update(1)
            if not done:  # ended or stopped inside an episode: a resumed run redoes it from the last episode end
                break
            sps = (global_step - progress.start_step) / (time.perf_counter() - progress.start)
            battle = {}  # a battle's outcome and the win rate; the known-answer task has neither
            if env.reference_returns() is None:
                counters["won"] = (counters["won"] + [float(won)])[-args.win_rate_window:]
                battle = {"charts/battle_won": float(won), "charts/win_rate": float(np.mean(counters["won"]))}
            log(global_step, {"charts/episodic_return": ep_return, "charts/episodic_length": ep_len} | battle
                | {"charts/SPS": sps})
            counters["global_step"] = global_step
            win = {"win": f"{battle['charts/win_rate']:.2f}"} if battle else {}
            progress.episode(global_step, ep_len, ret=f"{ep_return:.2f}", **win, sps=f"{sps:.0f}")
        # Algorithm 1: learn after every episode (not after the last one), or after every --train-every env steps
        every, redo_episode_end, work_logs, video = args.train_every, False, [], None
        learn = ((not every or global_step // every > counters["last_train"] // every)
                 and args.learning_starts <= global_step < args.total_timesteps and replay.size >= args.seq_len)
        evaluate_now = evaluation_due()
        before = None  # with --save-model, what a stop during this work saves: the run before it
        if args.save_model and (learn or evaluate_now):
            before = boundary(episode_end_work=True)
            if learn:  # training changes the networks: keep them as they are now
                before["learner"] = copy.deepcopy(learner.state_dict())
        try:  # the episode end's work; its logs are written once all of it is done
            if learn:
                counters["last_train"] = global_step
                times = {}
                with progress.timed("train"):
                    with timed(times, "model"):
                        model_logs = learner.train_model(replay, rng)
                    policy_logs = learner.train_policy(replay, rng, times)
                work_logs.append(mean_logs(model_logs) | mean_logs(policy_logs)
                                 | {f"time/{k}_s": v for k, v in times.items()} | {"charts/ent_coef": learner.ent_coef})
            if evaluate_now:
                eval_logs, video = evaluation()
                work_logs.append(eval_logs)
        except Stopped:  # the checkpoint (with --save-model) is the episode end before this work, which is redone
            at_boundary = before
            break
        except FloatingPointError as e:  # --max-nonfinite in a row: stop rather than train on garbage
            save(boundary())
            close()
            sys.exit(f"error: stopped at env step {global_step}: {e}; checkpoint written to {run_dir}")
        for metrics in work_logs:
            log(global_step, metrics)
        log_video(video)
        interval = args.checkpoint_interval
        due = args.save_model and (global_step == args.total_timesteps
                                   or interval and global_step // interval > counters["last_checkpoint"] // interval)
        if due:
            counters["last_checkpoint"] = global_step
        at_boundary = boundary()
        if due:
            save(at_boundary)
            saved = at_boundary
    if args.save_model and at_boundary is not saved:  # at the end, or when stopped: the last episode end
        save(at_boundary)
    if not progress.stop and evaluation_due():  # the run ended inside an episode: evaluate its final policy
        try:
            eval_logs, video = evaluation()
            log(global_step, eval_logs)
            log_video(video)
        except Stopped:  # the checkpoint is the last episode end, from which a resumed run redoes this evaluation
            pass
    if args.state_error_episodes and not progress.stop:
        write_state_error(run_dir, *state_error(eval_env, wm, actor, args, rng, device), args.world_model.upper())
    close()
    if progress.stop:
        sys.exit(128 + progress.stop[0])  # 130 for SIGINT, 143 for SIGTERM
