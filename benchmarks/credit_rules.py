"""Branch rollouts and time per training iteration of every --credit rule, for N = 2, 4, 6 agents, in one run.

    python benchmarks/credit_rules.py [--imag-batch-size 1] [--model-epochs 5] [--cases HalfCheetah:2x3 ...]

For each case the world model, the actor and the critic are built at the default (paper) settings of
macd_mamujoco.py and the replay buffer is filled with random-action data. The world-model phase is timed once per
case (it does not depend on the credit rule) over --model-epochs updates; imagination, credit computation and PPO
are timed over one imagination epoch and one PPO epoch of --imag-batch-size sequences. The default iteration is
then estimated as 100 model updates plus 5 x (imagination + 5 x (credit + PPO)), the last three scaled linearly
from --imag-batch-size to the default 16 sequences (printed as "scaled"). Branch rollouts are exact counts.
"""
import os
import sys
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import macd_mamujoco as macd  # noqa: E402
from time_iteration import fill_replay  # noqa: E402


@dataclass
class Bench:
    cases: list[str] = field(default_factory=lambda: ["HalfCheetah:2x3", "Ant:4x2", "HalfCheetah:6x1"])
    """scenario:agent_conf of each case (N = 2, 4, 6)"""
    credits: list[str] = field(default_factory=lambda: ["macd", "rmco", "coma", "shapley"])
    """the --credit rules to time"""
    imag_batch_size: int = 1
    """replayed sequences per measured imagination epoch (the default iteration uses 16)"""
    model_epochs: int = 5
    """world-model updates timed per case (the default iteration has 100)"""


bench = tyro.cli(Bench)
defaults = macd.Args()
print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; measured with {bench.imag_batch_size} of "
      f"{defaults.imag_batch_size} imagination sequences, {bench.model_epochs} of {defaults.model_epochs} model updates")
print("| N | case | credit | branches per start state | branch rollouts per iteration | credit s per PPO epoch "
      "(measured) | iteration s (scaled) | credit share |")
print("| --- | --- | --- | --- | --- | --- | --- | --- |")
for case in bench.cases:
    scenario, conf = case.split(":")
    args = replace(defaults, scenario=scenario, agent_conf=conf, imag_batch_size=bench.imag_batch_size, imag_epochs=1,
                   ppo_epochs=1, model_epochs=bench.model_epochs)
    macd.check_args(args)
    env = macd.make_env(scenario, conf, args.agent_obsk, args.max_episode_steps)
    rng = np.random.default_rng(args.seed)
    replay, _ = fill_replay(macd, args, env, rng)
    torch.manual_seed(args.seed)
    learner = macd.Learner(args, env, torch.device("cpu"))
    t0 = time.perf_counter()
    learner.train_model(replay, rng)
    per_update = (time.perf_counter() - t0) / bench.model_epochs
    for credit in bench.credits:
        learner.args = replace(args, credit=credit)
        times = {}
        logs = learner.train_policy(replay, rng, times)
        rollouts = logs[-1]["credit/branch_rollouts"]
        start_states = args.imag_batch_size * args.seq_len * args.imag_horizon
        scale = defaults.imag_batch_size / args.imag_batch_size
        cf, ppo = times["counterfactual"] * scale, times["ppo"] * scale
        iteration = (defaults.model_epochs * per_update + defaults.imag_epochs
                     * (times["imagination"] * scale + defaults.ppo_epochs * (cf + ppo)))
        full = rollouts // start_states * defaults.imag_batch_size * args.seq_len * args.imag_horizon \
            * defaults.imag_epochs * defaults.ppo_epochs
        share = defaults.imag_epochs * defaults.ppo_epochs * cf / iteration
        print(f"| {env.n_agents} | {case} | {credit} | {rollouts // start_states} | {full:,} | "
              f"{times['counterfactual']:.1f} | {iteration:.0f} | {100 * share:.0f} % |", flush=True)
    env.close()
