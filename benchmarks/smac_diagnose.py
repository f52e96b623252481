"""What a saved macd_smac run has learned about reward and attacking, over its whole replay buffer.

    python benchmarks/smac_diagnose.py runs/<run_name>     # a run written with --save-model

The world model filters the stored battles (posterior, in chunks of --seq-len steps, as in training); on those
model states it reports how well the reward head predicts the stored reward (which is the environment's times
--reward-scale), and, on the agent-steps where at least one attack action was available, how likely the policy
is to attack (sampled, and greedy) against a uniform choice among the available actions. Written for experiment 3
of the first round (docs/results.md), where the greedy SMAX policy stopped attacking.
"""
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import macd_smac  # noqa: E402
from envs.smac import make_env  # noqa: E402


@torch.inference_mode()
def diagnose(run_dir: str, chunks_per_batch: int = 256) -> dict:
    args = macd_smac.saved_args(run_dir)
    checkpoint = macd_smac.load_checkpoint(run_dir, args)
    env = make_env(args.map_name, args.backend, args.seed)
    learner = macd_smac.Learner(args, env, torch.device("cpu"))
    learner.load_state_dict(checkpoint["learner"])
    torch.manual_seed(args.seed)  # the posterior samples its latents: the same figures on every call
    wm, actor, L, attacks = learner.wm, learner.actor, args.seq_len, slice(env.first_attack, None)
    data = {k: v[:len(v) // L * L] for k, v in checkpoint["replay"].items()}  # whole chunks of L steps, oldest first
    seqs = {k: v.reshape(-1, L, *v.shape[1:]).transpose(0, 1) for k, v in data.items()}  # (L, chunks, ...)
    out = {k: [] for k in ("reward", "predicted", "can_attack", "attack_prob", "uniform", "greedy")}
    for i in range(0, seqs["reward"].shape[1], chunks_per_batch):  # a batch at a time: 200k steps at once need 22 GB
        seq = {k: v[:, i:i + chunks_per_batch] for k, v in seqs.items()}
        h, z = wm.observe(seq["obs"], seq["prev_act"], seq["first"])[:2]
        x, avail = torch.cat([h, z], -1), seq["avail"] > 0
        can_attack = avail[..., attacks].any(-1)
        out["reward"].append(seq["reward"].flatten())
        out["predicted"].append(wm.reward_cont(h, z)[0].flatten())
        out["can_attack"].append(can_attack.flatten())
        out["attack_prob"].append(actor.log_probs(x, avail).exp()[..., attacks].sum(-1)[can_attack])
        out["uniform"].append((avail[..., attacks].sum(-1) / avail.sum(-1))[can_attack])
        out["greedy"].append((actor.greedy(x, avail).argmax(-1) >= attacks.start)[can_attack])
    out = {k: torch.cat(v).float().numpy() for k, v in out.items()}
    reward, predicted = out["reward"], out["predicted"]
    return {"steps": len(reward), "stored_reward_std": float(reward.std()),
            "predicted_reward_std": float(predicted.std()),
            "reward_corr": float(np.corrcoef(reward, predicted)[0, 1]),
            "reward_r2": float(1 - ((reward - predicted) ** 2).mean() / reward.var()),
            "attack_available": float(out["can_attack"].mean()), "attack_prob": float(out["attack_prob"].mean()),
            "attack_prob_uniform": float(out["uniform"].mean()), "greedy_attacks": float(out["greedy"].mean())}


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python benchmarks/smac_diagnose.py runs/<run_name>")
    torch.set_num_threads(1)
    try:
        result = diagnose(sys.argv[1])
    except ValueError as e:
        sys.exit(f"error: {e}")
    for key, value in result.items():
        print(f"{key}: {value}" if isinstance(value, int) else f"{key}: {value:.4g}")
