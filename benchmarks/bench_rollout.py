"""Eq. 9's batched rollout alone, in seconds where bench_train.py takes minutes: one chunk of --cf-batch-size (1536)
branch rollouts of H_c = 8 steps at the default network sizes, HalfCheetah 2x3 and SMAX 2s3z, timed for this
checkout's scripts and (--baseline) other checkouts' in interleaved rounds, each case in a fresh process, best of 3
calls after a warm-up. --parts times the latent sampler and the attention alone in their former and present forms;
--profile prints where a chunk's time goes, operator by operator.

    python benchmarks/bench_rollout.py --baseline ../macd-e46c9f2 --rounds 3
    python benchmarks/bench_rollout.py --parts
    python benchmarks/bench_rollout.py --profile
"""
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from statistics import median

import torch
import torch.nn.functional as F
import tyro

CASES = ["mamujoco:HalfCheetah/2x3", "smac:2s3z"]


@dataclass
class Bench:
    baseline: tuple[str, ...] = ()
    """other checkouts whose scripts are timed in the same rounds"""
    rounds: int = 3
    """rounds of every case and checkout; the ratios are taken within a round"""
    parts: bool = False
    """instead: the latent sampler and the attention alone, former against present form"""
    profile: bool = False
    """instead: torch's operator profile of one chunk of each case, this checkout's scripts"""
    case: str | None = None
    """(internal) time this case and print seconds per chunk as JSON"""
    code: str | None = None
    """(internal) import the scripts of this checkout"""


def best_of(fn, calls: int = 3) -> float:
    fn()
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def chunk_seconds(case: str, code: str, profile: bool = False) -> float:
    sys.path.insert(0, os.path.abspath(code))
    script, env_name = case.split(":")
    macd = __import__(f"macd_{script}")
    args = macd.Args()
    env = macd.make_env(env_name, "smax", 0) if script == "smac" else macd.make_env(
        *env_name.split("/"), args.agent_obsk, args.max_episode_steps)
    torch.manual_seed(0)
    learner = macd.Learner(args, env, torch.device("cpu"))
    N, A = env.n_agents, env.act_dim
    B = args.cf_batch_size // (N + 1)
    with torch.inference_mode():
        a = (torch.eye(A)[torch.randint(0, A, (B, N))] if script == "smac" else torch.rand(B, N, A) * 2 - 1)
        h, z = learner.wm.img_step(*learner.wm.initial(B, "cpu"), a)  # a latent sample, whatever its sampler
        first = macd.coalition_actions(a, macd.macd_coalitions(N)[0], learner.default_action)

        def chunk():
            return macd.counterfactual_q(learner.wm, learner.actor, learner.slow_critic, h, z, first, args.cf_horizon,
                                         args.gamma)

        seconds = best_of(chunk)
        if profile:
            with torch.profiler.profile() as prof:
                chunk()
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12), file=sys.stderr)
        return seconds


def parts():
    """(agent rows of a HalfCheetah 2x3 chunk: 1536 x 2; SMAX 2s3z's: 1536 x 5) x 32 x 32 latents, 8 heads of 32."""
    torch.manual_seed(0)
    S, C, mix = 32, 32, 0.01

    def mixed(raw):
        return (1 - mix) * torch.softmax(raw.unflatten(-1, (S, C)), -1) + mix / C

    def gumbel_max(raw):  # the former sampler: Gumbel noise over all classes of log-probabilities
        logits = mixed(raw).log()
        noise = -torch.log(-torch.log(torch.rand_like(logits).clamp(1e-20, 1 - 1e-7)))
        return torch.zeros_like(logits).scatter_(-1, (logits + noise).argmax(-1, keepdim=True), 1.0)

    def inverse_cdf(raw):  # the present one: one uniform number per group
        probs = mixed(raw)
        u = torch.rand(probs.shape[:-1])
        index = (probs.cumsum(-1) < u.unsqueeze(-1)).sum(-1, keepdim=True).clamp(max=C - 1)
        return torch.zeros_like(probs).scatter_(-1, index, 1.0)

    def pairwise(q, k, v):  # attention as products over the N x N agent pairs
        scores = (q.unsqueeze(-3) * k.unsqueeze(-4)).sum(-1) / math.sqrt(q.shape[-1])
        return (scores.softmax(-2).unsqueeze(-1) * v.unsqueeze(-4)).sum(-3)

    def sdpa(q, k, v):  # the present one
        return F.scaled_dot_product_attention(*(t.transpose(-2, -3) for t in (q, k, v))).transpose(-2, -3)

    with torch.inference_mode():
        for name, rows in (("HalfCheetah 2x3", 1536 * 2), ("SMAX 2s3z", 1536 * 5)):
            raw = torch.randn(rows, S * C)
            old, new = best_of(lambda: gumbel_max(raw), 20), best_of(lambda: inverse_cdf(raw), 20)
            print(f"{name}: latent sample, Gumbel-max {1e3 * old:.1f} ms, inverse CDF {1e3 * new:.1f} ms")
        for n in (2, 5):
            q, k, v = (torch.randn(1536, n, 8, 32) for _ in range(3))
            old, new = best_of(lambda: pairwise(q, k, v), 20), best_of(lambda: sdpa(q, k, v).contiguous(), 20)
            print(f"N = {n}: attention over 1536 x {n} tokens, pairwise products {1e3 * old:.1f} ms, "
                  f"scaled_dot_product_attention {1e3 * new:.1f} ms")


def main(bench: Bench):
    if bench.case:
        print(json.dumps(chunk_seconds(bench.case, bench.code, bench.profile)))
        return
    if bench.parts:
        return parts()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if bench.profile:
        for case in CASES:
            print(case)
            subprocess.run([sys.executable, __file__, "--case", case, "--code", root, "--profile"], stdout=sys.stdout,
                           stderr=sys.stdout)
        return
    codes = [root, *bench.baseline]
    seconds = {(case, code): [] for case in CASES for code in codes}
    for _ in range(bench.rounds):
        for case in CASES:
            for code in codes:
                out = subprocess.run([sys.executable, __file__, "--case", case, "--code", code], capture_output=True,
                                     text=True)
                if out.returncode:
                    sys.exit(f"error: {case} with {code}: {(out.stderr.strip().splitlines() or [''])[-1]}")
                seconds[case, code].append(json.loads(out.stdout.strip().splitlines()[-1]))
    for case in CASES:
        for code in codes:
            print(f"{case} ({code}): {' '.join(f'{s:.2f}' for s in seconds[case, code])} s per chunk")
        for code in bench.baseline:
            ratios = sorted(o / n for o, n in zip(seconds[case, code], seconds[case, root]))
            print(f"{case}: this checkout {median(ratios):.2f}x faster than {code} (median of {len(ratios)} rounds, "
                  f"range {ratios[0]:.2f}-{ratios[-1]:.2f}x)")


if __name__ == "__main__":
    main(tyro.cli(Bench))
