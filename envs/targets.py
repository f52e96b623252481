"""Cooperative tasks with known answers: the learning check of both scripts (docs/known_answer.md).

Each of N agents sees only its own private target and is rewarded for reaching it; the team reward is the mean of
the agents' own terms, so agent i's action moves only term i, and the right credit for agent i is exactly its own
term. L lazy agents ("NxA+L") observe a target too, but their actions change nothing and they have no term, so
the right credit for them is zero. The optimum and the value of uniform random actions are known for every
episode, so an evaluation's return is scored as `normalized_return`: 0 = uniform random actions, 1 = the optimum.

- `Targets` (continuous, `macd_mamujoco.py --scenario Targets --agent-conf 4x2`): agent i at position p_i in
  [-1, 1]^A with a target g_i drawn per episode; its action a_i in [-1, 1]^A moves it by STEP * a_i (clipped to the
  box); r_t = -mean_i |p_i - g_i| (Euclidean) after the move. Optimum: every coordinate moves straight at its
  target, which is closest at every step at once; random: estimated per episode over RANDOM_ROLLOUTS rollouts.
- `DiscreteTargets` (`macd_smac.py --backend targets --map-name 4x5`): agent i sees its target t_i of A, drawn per
  episode, and its cell, which its action sets; r_{t+1} = mean_i [a_i = t_i], visible in o_{t+1}. Optimum 1 a step,
  random 1/A a step.

Interfaces: `Targets` is shaped like envs.mamujoco.MaMuJoCo, `DiscreteTargets` like envs.smac.SMAX.
"""
import re

import numpy as np

STEP = 0.25  # displacement of a full action: the box's width takes 8 steps
RANDOM_ROLLOUTS = 256
EPISODE_STEPS = 25


def parse_conf(conf: str, what: str) -> tuple[int, int, int]:
    """"NxA" or "NxA+L" -> (N, A, L); ValueError, one line, otherwise."""
    m = re.fullmatch(r"(\d+)x(\d+)(?:\+(\d+))?", conf)
    if not m or int(m[1]) < 1 or int(m[2]) < 1:
        raise ValueError(f"{what} {conf!r} is not NxA or NxA+L (N >= 1 agents with A actions, L lazy agents), "
                         "e.g. 4x2 or 4x2+2")
    return int(m[1]), int(m[2]), int(m[3] or 0)


def normalized_return(returns, references) -> float:
    """(sum R - sum R_random) / (sum R_optimal - sum R_random) over episodes: 0 = random actions, 1 = optimum."""
    random_, optimal = np.asarray(references, np.float64).sum(0)
    return float((np.sum(returns) - random_) / (optimal - random_))


class _Task:
    """What both tasks share: one numpy generator, saved and restored by the checkpoints."""

    def rng_state(self):
        return self.rng.bit_generator.state

    def set_rng_state(self, state):
        self.rng.bit_generator.state = state

    def close(self):
        pass


class Targets(_Task):
    """Continuous targets; shaped like envs.mamujoco.MaMuJoCo (obs (N+L, 2A): own position then own target)."""

    def __init__(self, agent_conf: str, max_episode_steps: int = EPISODE_STEPS, render_mode: str | None = None):
        if render_mode is not None:
            raise ValueError("Targets draws no video; drop --capture-video")
        self.active, A, lazy = parse_conf(agent_conf, "--agent-conf")
        self.n_agents, self.obs_dim, self.act_dim = self.active + lazy, 2 * A, A
        self.state_dim, self.max_steps = self.n_agents * self.obs_dim, max_episode_steps
        self.obs_mask = np.ones((self.n_agents, self.obs_dim), np.float32)
        self.act_mask = np.ones((self.n_agents, A), np.float32)
        self.act_low, self.act_high = -self.act_mask, self.act_mask.copy()
        self.obs_index = np.arange(self.state_dim).reshape(self.n_agents, self.obs_dim)  # the state is every obs
        self.rng = np.random.default_rng()

    def _obs(self):
        obs = np.concatenate([self.pos, self.goal], -1).astype(np.float32)
        return obs, obs.flatten()

    def _rewards(self, pos):
        """r for positions (..., N+L, A): minus the mean distance of the active agents to their targets."""
        return -np.linalg.norm(pos[..., : self.active, :] - self.goal[: self.active], axis=-1).mean(-1)

    def reset(self, seed: int | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.pos = self.rng.uniform(-1, 1, (self.n_agents, self.act_dim))
        self.goal = self.rng.uniform(-1, 1, (self.n_agents, self.act_dim))
        self.t = 0
        # the episode's known answers; the random rollouts draw from their own generator (seeded from this one)
        random_rng = np.random.default_rng(self.rng.integers(2 ** 63))
        pos, opt, rand, optimal = self.pos.copy(), self.pos.copy(), 0.0, 0.0
        pos = np.broadcast_to(pos, (RANDOM_ROLLOUTS, *pos.shape)).copy()
        for _ in range(self.max_steps):
            pos = np.clip(pos + STEP * random_rng.uniform(-1, 1, pos.shape), -1, 1)
            opt = opt + np.clip(self.goal - opt, -STEP, STEP)
            rand, optimal = rand + self._rewards(pos).mean(), optimal + self._rewards(opt)
        self.references = (float(rand), float(optimal))
        return self._obs()

    def step(self, actions: np.ndarray):
        """actions (N+L, A) in [-1, 1]; the lazy agents' are ignored. Returns obs, state, reward, terminated,
        truncated."""
        move = STEP * np.clip(actions[: self.active], -1, 1)
        self.pos[: self.active] = np.clip(self.pos[: self.active] + move, -1, 1)
        self.t += 1
        return (*self._obs(), float(self._rewards(self.pos)), False, self.t >= self.max_steps)

    def reference_returns(self):
        """(expected return of uniform random actions, optimal return) of the current episode."""
        return self.references


class DiscreteTargets(_Task):
    """Discrete targets; shaped like envs.smac.SMAX. Obs (N+L, 2A): the one-hot of the agent's target, drawn per
    episode, and the one-hot of its cell, which is its last action (random at the reset)."""

    def __init__(self, map_name: str, seed: int = 0):
        self.active, A, lazy = parse_conf(map_name, "--map-name")
        self.n_agents, self.n_actions, self.act_dim, self.obs_dim = self.active + lazy, A, A, 2 * A
        self.state_dim, self.max_steps = self.n_agents * 2 * A, EPISODE_STEPS
        self.obs_mask, self.obs_index = np.ones((self.n_agents, 2 * A), np.float32), None
        self.noop_action = self.first_attack = None  # no stop and no attack actions
        self.rng = np.random.default_rng(seed)

    def _obs(self):
        eye = np.eye(self.n_actions, dtype=np.float32)
        obs = np.concatenate([eye[self.target], eye[self.cell]], -1)
        return obs, obs.flatten(), np.ones((self.n_agents, self.n_actions), np.float32)

    def reset(self):
        self.t = 0
        self.target, self.cell = self.rng.integers(0, self.n_actions, (2, self.n_agents))
        return self._obs()

    def step(self, actions: np.ndarray):
        """actions (N+L,) indices: the active agents move to that cell. Returns obs, state, avail, reward,
        terminated, truncated, won (never)."""
        self.cell[: self.active] = np.asarray(actions)[: self.active]
        reward = float((self.cell[: self.active] == self.target[: self.active]).mean())
        self.t += 1
        return (*self._obs(), reward, False, self.t >= self.max_steps, False)

    def reference_returns(self):
        return (self.max_steps / self.n_actions, float(self.max_steps))
