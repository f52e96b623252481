"""Training-speed harness: each phase of Algorithm 1 at the scripts' default (paper) settings, against the machine's
matrix-multiply peak, measured in each case's own process (this machine's speed drifts between minutes).

    python benchmarks/bench_train.py                 # every case (about 15 minutes on 2 CPU cores)
    python benchmarks/bench_train.py --quick         # a smoke test of the harness, under 2 minutes
    python benchmarks/bench_train.py --precision bf16 --cases mamujoco:HalfCheetah/2x3:macd:8
    python benchmarks/bench_train.py --cuda          # on the GPU, against the GPU's matrix-multiply peak
    python benchmarks/bench_train.py --baseline ../macd-e46c9f2 --repeats 3 --cases mamujoco:HalfCheetah/2x3:macd:8
    python benchmarks/bench_train.py --flags="--hidden-dim 128 --imag-batch-size 4" --cases smac:2s3z:macd:8

A case is script:environment:credit:H_c (environment: scenario/agent_conf or a SMAX map). Each case runs in its own
process (so that its peak memory is its own): it fills the replay buffer with real random-action steps, measures
data collection with the policy (posterior filter and actor on every step), then --model-updates world-model
updates, one imagination epoch of --imag-batch-size replayed sequences, one PPO epoch of credit computation and
PPO updates. FLOPs are counted by torch's FlopCounterMode (matrix products and attention). The default iteration
(the scripts' epochs and imagination batch) is estimated by scaling the measured phases linearly; the counts
of the estimate are printed with it. Ratios between cases are measured in the same run.
"""
import json
import os
import resource
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from statistics import median
from typing import Literal

import numpy as np
import torch
import tyro
from torch.utils.flop_counter import FlopCounterMode

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

FULL = ["mamujoco:HalfCheetah/2x3:macd:1", "mamujoco:HalfCheetah/2x3:macd:8", "mamujoco:HalfCheetah/2x3:macd:20",
        "mamujoco:HalfCheetah/2x3:rmco:8", "mamujoco:Ant/4x2:macd:8", "mamujoco:HalfCheetah/6x1:macd:8",
        "smac:2s3z:macd:8", "smac:2s3z:rmco:8"]
QUICK = ["mamujoco:HalfCheetah/2x3:macd:1", "mamujoco:HalfCheetah/2x3:macd:8", "mamujoco:HalfCheetah/2x3:rmco:8",
         "smac:3m:macd:8"]


@dataclass
class Bench:
    cases: list[str] | None = None
    """script:environment:credit:H_c of each case (default: all below, or with --quick the smoke-test cases)"""
    quick: bool = False
    """the smoke-test sizes (and cases): a few small measurements, not figures to report"""
    cuda: bool = False
    """measure on the GPU (the peak too); every timed phase ends with a device synchronisation"""
    precision: Literal["fp32", "bf16"] = "fp32"
    """--precision of the scripts (bf16: the rollouts without gradients autocast to bfloat16)"""
    imag_batch_size: int = 2
    """replayed sequences of the measured imagination epoch (scaled to the script's default)"""
    model_updates: int = 5
    """world-model updates measured (scaled to the script's --model-epochs)"""
    collect_steps: int = 300
    """env steps of the measured data collection with the policy"""
    flags: str = ""
    """the scripts' flags on top of their defaults, for every case: what a grid's configuration costs, e.g.
    --flags="--hidden-dim 128 --imag-batch-size 4" (the iteration is scaled to their schedule)"""
    compare_precision: bool = False
    """instead of the cases: bf16 (and the plain products of latent_linear) against fp32 advantages on the same
    imagined states and random numbers"""
    baseline: tuple[str, ...] = ()
    """other checkouts (an older commit's worktree, prepared as docs/performance.md says): every case also runs with
    their scripts, right after this checkout's, and the ratios of the default iterations are printed"""
    repeats: int = 1
    """run every case (with every checkout) this many times, in interleaved rounds; ratios are taken within a round
    and their median and range printed (this machine's speed drifts by 10-30 % between minutes)"""
    case: str | None = None
    """(internal) run this one case and print its figures as JSON"""
    code: str | None = None
    """(internal) import the scripts of this checkout instead of this one's"""


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def matmul_peak(dtype, device, quick: bool = False) -> float:
    """GFLOP/s of a matrix product on the device (2048^3 on the CPU with all of torch's threads, 8192^3 on a GPU;
    with quick, a quarter of the size: a CPU without bf16 units, AVX2 only, takes 13 s a 2048^3 bf16 product)."""
    n, reps = (8192, 20) if device.type == "cuda" else (2048, 5)
    n = n // 4 if quick else n
    a, b = torch.randn(n, n, dtype=dtype, device=device), torch.randn(n, n, dtype=dtype, device=device)
    for _ in range(2):
        a @ b
    sync(device)
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    sync(device)
    return reps * 2 * n ** 3 / (time.perf_counter() - t0) / 1e9


def flops(fn) -> float:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def build(macd, env_name: str, flags: list[str]):
    """The script's Args (its defaults, then flags) on env_name (a SMAX map, or scenario/agent_conf) and the env."""
    args = tyro.cli(macd.Args, args=flags)
    if macd.__name__ == "macd_smac":
        args = replace(args, map_name=env_name)
        macd.check_args(args)  # sets the map's Table 1 budget
        return args, macd.make_env(env_name, "smax", 0)
    scenario, conf = env_name.split("/")
    args = replace(args, scenario=scenario, agent_conf=conf)
    return args, macd.make_env(scenario, conf, args.agent_obsk, args.max_episode_steps)


def measure(bench: Bench, case: str) -> dict:
    from time_iteration import fill_replay  # this checkout's helper; it puts this checkout first on sys.path

    if bench.code:  # so the other checkout's scripts (and envs/) go in front of it only now
        sys.path.insert(0, os.path.abspath(bench.code))

    script, env_name, credit, hc = case.split(":")
    discrete = script == "smac"
    macd = __import__(f"macd_{script}")
    defaults, env = build(macd, env_name, shlex.split(bench.flags))
    args = replace(defaults, credit=credit, cf_horizon=int(hc), precision=bench.precision,
                   imag_batch_size=bench.imag_batch_size, imag_epochs=1, ppo_epochs=1, model_epochs=bench.model_updates)
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    replay, _ = fill_replay(macd, args, env, rng)
    device = torch.device("cuda" if bench.cuda else "cpu")
    torch.backends.cuda.matmul.allow_tf32 = False  # fp32 means fp32 on a GPU too
    learner = macd.Learner(args, env, device)
    # data collection with the policy: posterior filter + actor every step, then the environment
    h, z = learner.wm.initial(1, device)
    obs, _, *avail = env.reset()
    prev_act, first = np.zeros((env.n_agents, env.act_dim), np.float32), 1.0
    t0 = time.perf_counter()
    for _ in range(bench.collect_steps):
        if discrete:
            h, z, prev_act = macd.policy_step(learner.wm, learner.actor, h, z, obs, prev_act, first, avail[0])
            obs, _, avail[0], _, terminated, truncated, _ = env.step(prev_act.argmax(-1))
        else:
            h, z, prev_act = macd.policy_step(learner.wm, learner.actor, h, z, obs, prev_act, first)
            obs, _, _, terminated, truncated = env.step(prev_act)
        first = 0.0
        if terminated or truncated:
            obs, _, *avail = env.reset()
            h, z, first = *learner.wm.initial(1, device), 1.0
    collect_sps = bench.collect_steps / (time.perf_counter() - t0)

    peak = matmul_peak(torch.bfloat16 if bench.precision == "bf16" else torch.float32, device, bench.quick)
    batch = replay.sample(rng, args.model_batch_size, args.seq_len, device)
    model_flop = flops(lambda: learner.wm.loss(batch, args)[0].backward())
    times = {}
    sync(device)
    with macd.timed(times, "model"):
        learner.train_model(replay, rng)
        sync(device)
    with macd.timed(times, "imagination"):
        d = learner.imagination_batch(replay, rng)
        sync(device)
    with macd.timed(times, "credit"):
        adv, rollouts = learner.advantages(d)
        sync(device)
    small = {k: v[:256] for k, v in d.items()}
    learner.args = replace(args, precision="fp32")  # the same count; FlopCounterMode trips over autocast's GRU
    credit_flop = flops(lambda: learner.advantages(small)) * len(adv) / 256
    learner.args = args
    with macd.timed(times, "ppo"):
        for mb in torch.randperm(len(adv), device=device).split(args.ppo_minibatch_size):
            learner.ppo_update(d, adv / (adv.std() + 1e-8), mb)
        sync(device)
    scale = defaults.imag_batch_size / args.imag_batch_size
    per_update = times["model"] / args.model_epochs
    # --cf-every imag-epoch computes Eq. 9 once per imagination epoch (older checkouts lack the flag: every PPO epoch)
    credit_epochs = 1 if getattr(defaults, "cf_every", "ppo-epoch") == "imag-epoch" else defaults.ppo_epochs
    iteration = {"model": defaults.model_epochs * per_update, "imagination": defaults.imag_epochs * scale
                 * times["imagination"], "credit": defaults.imag_epochs * credit_epochs * scale * times["credit"],
                 "ppo": defaults.imag_epochs * defaults.ppo_epochs * scale * times["ppo"]}
    bytes_per_step = sum(v[0].nbytes for v in replay.data.values())
    return {"case": case, "N": env.n_agents, "peak_gflops": peak, "collect_sps": collect_sps, "model_update_ms": 1000 * per_update,
            "model_gflops": model_flop / per_update / 1e9, "imagination_ms": 1000 * times["imagination"],
            "credit_ms": 1000 * times["credit"], "credit_gflops": credit_flop / times["credit"] / 1e9 if rollouts else 0,
            "ppo_ms": 1000 * times["ppo"], "iteration_s": iteration, "branch_rollouts": rollouts,
            "peak_rss_gb": (torch.cuda.max_memory_allocated() / 2 ** 30 if bench.cuda else
                            resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20),
            "replay_bytes_per_step": bytes_per_step}


def compare_precision():
    """Eq. 9 advantages at the defaults (600 imagined states of one replayed sequence, a world model after 30 updates
    on real random-action data, reward and critic output layers drawn at random), HalfCheetah 2x3 and SMAX 2s3z: against fp32, bf16 with the same random numbers, fp32
    with other random numbers (the Monte-Carlo noise of the rollouts), and fp32 with the latent's products as plain
    matrix products instead of gathers (latent_linear), the same random numbers."""
    import torch.nn.functional as F
    from time_iteration import fill_replay

    for script, env_name in (("mamujoco", "HalfCheetah/2x3"), ("smac", "2s3z")):
        macd = __import__(f"macd_{script}")
        args, env = build(macd, env_name, ["--imag-batch-size", "1", "--model-epochs", "30"])
        rng = np.random.default_rng(0)
        replay, _ = fill_replay(macd, args, env, rng)
        torch.manual_seed(0)
        learner = macd.Learner(args, env, torch.device("cpu"))
        learner.train_model(replay, rng)
        with torch.no_grad():  # Q of order 0.1, not 0: the zero-initialised heads predict about 0 on SMAX's random data
            for head in (learner.wm.reward_head, learner.slow_critic.head):
                torch.nn.init.normal_(head[-1].weight, std=0.01)
        d = {k: v[:600] for k, v in learner.imagination_batch(replay, rng).items()}
        gathers, adv = macd.latent_linear, {}
        plain = lambda x, weight, bias, latent: F.linear(x, weight, bias)  # noqa: E731
        for name, precision, seed, linear in (("fp32", "fp32", 1, gathers), ("bf16, same random numbers", "bf16", 1, gathers),
                                              ("fp32, other random numbers", "fp32", 2, gathers),
                                              ("plain products, same random numbers", "fp32", 1, plain)):
            learner.args, macd.latent_linear = replace(args, precision=precision), linear
            torch.manual_seed(seed)
            t0 = time.perf_counter()
            adv[name] = learner.advantages(d)[0].flatten()
            print(f"{env_name}, {name}: {time.perf_counter() - t0:.2f} s")
        macd.latent_linear = gathers
        ref = adv.pop("fp32")
        for name, other in adv.items():
            diff = other - ref
            print(f"{env_name}, {name}: difference {100 * diff.std() / ref.std():.0f} % of the advantages' std (at most "
                  f"{diff.abs().max():.1e}; {int((diff.abs() > 1e-6).sum())} of {len(diff)} agent-states apart by more "
                  f"than 1e-6), correlation {torch.corrcoef(torch.stack([ref, other]))[0, 1]:.2f}, same sign "
                  f"{100 * ((other > 0) == (ref > 0)).float().mean():.0f} %")


def main(bench: Bench):
    if bench.compare_precision:
        return compare_precision()
    if bench.case:
        print(json.dumps(measure(bench, bench.case)))
        return
    if bench.quick:
        bench = replace(bench, cases=bench.cases or QUICK, imag_batch_size=1, model_updates=2, collect_steps=100)
    bench = replace(bench, cases=bench.cases or FULL)
    if bench.cuda and not torch.cuda.is_available():
        sys.exit("error: --cuda given but torch sees no GPU")
    where = torch.cuda.get_device_name() if bench.cuda else f"CPU, {torch.get_num_threads()} threads"
    print(f"torch {torch.__version__}, {where}, precision {bench.precision}; matmul peak measured in each case's "
          "own process, just before its world-model updates (% peak is against it)")
    print("| case | N | matmul peak GFLOP/s | collect steps/s | model update ms (GFLOP/s, % peak) | imagination ms | credit ms "
          "(GFLOP/s, % peak) | PPO ms | default iteration s (model / imag / credit / PPO) | peak RSS GB | "
          "replay B/step |" + (" (peak memory: GPU)" if bench.cuda else ""))
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    runs = {code: {case: [] for case in bench.cases} for code in [None, *bench.baseline]}  # code -> case -> rounds
    flags = ["--precision", bench.precision, "--imag-batch-size", str(bench.imag_batch_size), "--model-updates",
             str(bench.model_updates), "--collect-steps", str(bench.collect_steps), f"--flags={bench.flags}",
             *["--cuda"] * bench.cuda, *["--quick"] * bench.quick]
    order = [(case, code) for case in bench.cases for _ in range(bench.repeats) for code in runs]
    for case, code in order:  # a case with this checkout's code, then (with --baseline) with the others', per round
        command = [sys.executable, __file__, "--case", case, *flags] + ["--code", code] * bool(code)
        out = subprocess.run(command, capture_output=True, text=True)
        if out.returncode:
            sys.exit(f"error: case {case} failed{' with ' + code if code else ''}: "
                     f"{(out.stderr.strip().splitlines() or [''])[-1]}")
        r = json.loads(out.stdout.strip().splitlines()[-1])
        runs[code][case].append(r)
        it, peak = r["iteration_s"], r["peak_gflops"]
        print(f"| {case}{f' ({code})' * bool(code)} | {r['N']} | {peak:.0f} | {r['collect_sps']:.0f} | {r['model_update_ms']:.0f} ({r['model_gflops']:.0f}, "
              f"{100 * r['model_gflops'] / peak:.0f} %) | {r['imagination_ms']:.0f} | {r['credit_ms']:.0f} "
              f"({r['credit_gflops']:.0f}, {100 * r['credit_gflops'] / peak:.0f} %) | {r['ppo_ms']:.0f} | "
              f"{sum(it.values()):.0f} ({it['model']:.0f} / {it['imagination']:.0f} / {it['credit']:.0f} / "
              f"{it['ppo']:.0f}) | {r['peak_rss_gb']:.2f} | {r['replay_bytes_per_step']} |", flush=True)
    print(f"measured per case: {bench.model_updates} world-model updates, {bench.imag_batch_size} replayed sequences; "
          "default iteration = model_epochs updates + imag_epochs x (imagination + ppo_epochs x (credit + PPO)) at "
          "each script's default imagination batch (credit once per imagination epoch with --cf-every imag-epoch)")
    for code in bench.baseline:
        for case in bench.cases:
            pairs = list(zip(runs[code][case], runs[None][case]))  # (baseline, this checkout) of each round
            faster = sorted(sum(old["iteration_s"].values()) / sum(new["iteration_s"].values()) for old, new in pairs)
            credit = sorted(old["credit_ms"] / new["credit_ms"] for old, new in pairs)
            print(f"{case} against {code}: this checkout's default iteration {median(faster):.2f}x faster, credit "
                  f"phase {median(credit):.2f}x (median of {len(pairs)} rounds; range {faster[0]:.2f}-"
                  f"{faster[-1]:.2f}x and {credit[0]:.2f}-{credit[-1]:.2f}x)")
    # below: the fastest round of each case (the least disturbed by the machine)
    results = {case: min(rs, key=lambda r: sum(r["iteration_s"].values())) for case, rs in runs[None].items()}
    one, twenty = "mamujoco:HalfCheetah/2x3:macd:1", "mamujoco:HalfCheetah/2x3:macd:20"
    if one in results and twenty in results:
        ratio = sum(results[twenty]["iteration_s"].values()) / sum(results[one]["iteration_s"].values())
        print(f"time(H_c = 20) / time(H_c = 1) per iteration, HalfCheetah 2x3: {ratio:.1f} (paper, Fig. 6: 5)")
    main_case = "mamujoco:HalfCheetah/2x3:macd:8"
    if main_case in results:
        r = results[main_case]
        hours = 100 * (sum(r["iteration_s"].values()) + 1000 / r["collect_sps"]) / 3600
        print(f"HalfCheetah 2x3 at the defaults, 100k env steps (100 episodes of 1000 steps): about {hours:.1f} h "
              f"(target 3 h); replay of 100k steps: {100_000 * r['replay_bytes_per_step'] / 2 ** 20:.0f} MiB")


if __name__ == "__main__":
    main(tyro.cli(Bench))
