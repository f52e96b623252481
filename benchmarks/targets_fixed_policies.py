"""Normalised return of fixed policies on the continuous known-answer task (envs/targets.py), the yardstick for a
barely trained actor whose greedy action hardly depends on its observation:

    python benchmarks/targets_fixed_policies.py --agent-conf 4x2

0 is uniform random actions, 1 the optimum; 64 episodes of seeds 0-63.
"""
from dataclasses import dataclass
import os
import sys

import numpy as np
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from envs.targets import STEP, Targets, normalized_return  # noqa: E402


@dataclass
class Config:
    agent_conf: str = "4x2"
    """NxA+L of the task"""
    episodes: int = 64
    """episodes per policy, seeds 0 to episodes - 1"""


def half_step(pos):
    a = np.zeros_like(pos)
    a[:, 0] = 0.5
    return a


POLICIES = {  # every agent's action from its own position and target, (N, A) each
    "stand still (a = 0)": lambda pos, goal: np.zeros_like(pos),
    "one constant half step (a = (0.5, 0, ...))": lambda pos, goal: half_step(pos),
    "one constant full step (a = (1, 1, ...))": lambda pos, goal: np.ones_like(pos),
    "away from the centre (a = sign(p))": lambda pos, goal: np.sign(pos),
    "straight at the target (the optimum)": lambda pos, goal: np.clip((goal - pos) / STEP, -1, 1),
}


def main(cfg: Config):
    env = Targets(cfg.agent_conf)
    for name, policy in POLICIES.items():
        returns, references = [], []
        for seed in range(cfg.episodes):
            obs, _ = env.reset(seed=seed)
            total, done = 0.0, False
            while not done:
                obs, _, reward, terminated, truncated = env.step(policy(*np.split(obs, 2, -1)))
                total, done = total + reward, terminated or truncated
            returns.append(total)
            references.append(env.reference_returns())
        print(f"{name}: normalised return {normalized_return(returns, references):+.2f}")


if __name__ == "__main__":
    main(tyro.cli(Config))
