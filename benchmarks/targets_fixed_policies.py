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
from envs.targets import Targets, normalized_return  # noqa: E402


@dataclass
class Config:
    agent_conf: str = "4x2"
    """NxA+L of the task"""
    episodes: int = 64


POLICIES = {  # obs (N, 2A): own position, then own target
    "stand still (a = 0)": lambda obs: np.zeros_like(obs[:, : obs.shape[1] // 2]),
    "one constant half step (a = (0.5, 0, ...))": lambda obs: np.eye(obs.shape[1] // 2)[np.zeros(len(obs), int)] * 0.5,
    "one constant full step (a = (1, 1, ...))": lambda obs: np.ones_like(obs[:, : obs.shape[1] // 2]),
    "away from the centre (a = sign(p))": lambda obs: np.sign(obs[:, : obs.shape[1] // 2]),
    "straight at the target (the optimum)": lambda obs: np.clip((obs[:, obs.shape[1] // 2:] - obs[:, : obs.shape[1] // 2])
                                                               / 0.25, -1, 1),
}


def main(cfg: Config):
    env = Targets(cfg.agent_conf)
    for name, policy in POLICIES.items():
        returns, references = [], []
        for seed in range(cfg.episodes):
            obs, _ = env.reset(seed=seed)
            total, done = 0.0, False
            while not done:
                obs, _, reward, terminated, truncated = env.step(policy(obs))
                total, done = total + reward, terminated or truncated
            returns.append(total)
            references.append(env.reference_returns())
        print(f"{name}: normalised return {normalized_return(returns, references):+.2f}")


if __name__ == "__main__":
    main(tyro.cli(Config))
