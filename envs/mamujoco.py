"""Multi-Agent MuJoCo (gymnasium-robotics mamujoco_v1) as arrays with a fixed agent axis N.

Observations are padded to the largest agent's size and actions to the largest agent's action size;
`obs_mask` / `act_mask` (N, dim) mark the real entries, and `obs_index` (N, obs_dim) names the global-state entry
behind each observation entry. The team reward is the same for every agent
(REFERENCE.md section 3), so one scalar is returned.
"""
import contextlib
import io
import re
import warnings

import numpy as np

from envs.targets import EPISODE_STEPS, Targets, parse_conf

# Valid agent confs per scenario (gymnasium_robotics/envs/multiagent_mujoco/obsk.py, version 1.4.2).
AGENT_CONFS = {
    "HalfCheetah": ["2x3", "6x1"],
    "Ant": ["2x4", "2x4d", "4x2"],
    "Hopper": ["3x1"],
    "Humanoid": ["9|8"],
    "HumanoidStandup": ["9|8"],
    "Reacher": ["2x1"],
    "Pusher": ["3p"],
    "Swimmer": ["2x1"],
    "Walker2d": ["2x3"],
    "ManySegmentSwimmer": ["NxK, e.g. 10x2"],
    "ManySegmentAnt": ["NxK, e.g. 2x3"],
    "Targets": ["NxA or NxA+L, e.g. 4x2+2 (envs/targets.py)"],
}


def check_env_args(scenario: str, agent_conf: str, agent_obsk: int) -> None:
    """Raise ValueError (one line, naming the valid choices) for a scenario or conf MaMuJoCo lacks."""
    if scenario == "CoupledHalfCheetah":  # obsk.py indexes data.ten_J as a dense matrix, which mujoco 3 does not give
        raise ValueError("CoupledHalfCheetah fails inside gymnasium-robotics 1.4.2 (IndexError in its tendon "
                         "observation); choose another scenario")
    if scenario == "Targets":
        parse_conf(agent_conf, "--agent-conf")
    elif scenario not in AGENT_CONFS:
        raise ValueError(f"unknown --scenario {scenario!r}; choose from {', '.join(AGENT_CONFS)}")
    elif not (re.fullmatch(r"\d+x\d+", agent_conf) if scenario.startswith("ManySegment")
              else agent_conf in AGENT_CONFS[scenario]):
        raise ValueError(f"--agent-conf {agent_conf!r} is not one of {scenario}'s: {', '.join(AGENT_CONFS[scenario])}")
    if agent_obsk < 0:
        raise ValueError(f"--agent-obsk must be >= 0, got {agent_obsk}")


def default_episode_steps(scenario: str) -> int:
    """MuJoCo v5's default episode length, or the Targets task's."""
    return EPISODE_STEPS if scenario == "Targets" else 1000


def make_env(scenario: str, agent_conf: str, agent_obsk: int = 0, max_episode_steps: int | None = None,
             render_mode: str | None = None):
    """MaMuJoCo, or the known-answer Targets task (envs/targets.py)."""
    check_env_args(scenario, agent_conf, agent_obsk)
    steps = max_episode_steps or default_episode_steps(scenario)
    if scenario == "Targets":
        return Targets(agent_conf, steps, render_mode)
    return MaMuJoCo(scenario, agent_conf, agent_obsk, steps, render_mode)


class MaMuJoCo:
    def __init__(self, scenario: str, agent_conf: str, agent_obsk: int = 0, max_episode_steps: int = 1000,
                 render_mode: str | None = None):
        check_env_args(scenario, agent_conf, agent_obsk)
        # farama_notifications prints an Adroit notice on import, irrelevant to MaMuJoCo
        with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
            warnings.simplefilter("ignore")
            from gymnasium_robotics import mamujoco_v1

            # agent_obsk=None would silently make ONE agent (REFERENCE.md), hence the explicit int
            self.env = mamujoco_v1.parallel_env(scenario, agent_conf, agent_obsk=agent_obsk,
                                                max_episode_steps=max_episode_steps, render_mode=render_mode)
        self.agents = list(self.env.possible_agents)
        self.max_steps = max_episode_steps
        self.n_agents = len(self.agents)
        obs_dims = [self.env.observation_space(a).shape[0] for a in self.agents]
        act_dims = [self.env.action_space(a).shape[0] for a in self.agents]
        self.obs_dim, self.act_dim = max(obs_dims), max(act_dims)
        self.state_dim = self.env.single_agent_env.observation_space.shape[0]
        self.obs_mask = np.array([[j < d for j in range(self.obs_dim)] for d in obs_dims], dtype=np.float32)
        self.act_mask = np.array([[j < d for j in range(self.act_dim)] for d in act_dims], dtype=np.float32)
        self.act_low = np.zeros((self.n_agents, self.act_dim), np.float32)
        self.act_high = np.zeros((self.n_agents, self.act_dim), np.float32)
        for i, a in enumerate(self.agents):
            self.act_low[i, : act_dims[i]] = self.env.action_space(a).low
            self.act_high[i, : act_dims[i]] = self.env.action_space(a).high
        self._act_dims = act_dims
        self._frames = None  # a list while recording
        # obs_index[i, j]: the entry of the global state that agent i's observation entry j copies (-1: padding);
        # gymnasium-robotics' observation factorization, used to map predicted observations onto the state (Fig. 5b).
        # None where the scenario has none (Reacher, Pusher, CoupledHalfCheetah).
        factorization = self.env.observation_factorization
        self.obs_index = None
        if isinstance(factorization, dict) and all(len(factorization[a]) == d for a, d in zip(self.agents, obs_dims)):
            self.obs_index = np.full((self.n_agents, self.obs_dim), -1, np.int64)
            for i, a in enumerate(self.agents):
                self.obs_index[i, : obs_dims[i]] = factorization[a]

    def _obs(self, obs: dict) -> np.ndarray:
        out = np.zeros((self.n_agents, self.obs_dim), np.float32)
        for i, a in enumerate(self.agents):
            out[i, : obs[a].shape[0]] = obs[a]
        return out

    def reset(self, seed: int | None = None):
        """Returns observations (N, obs_dim) and the global state (state_dim,)."""
        obs, _ = self.env.reset(seed=seed)
        self._record()
        if seed is not None:
            for i, a in enumerate(self.agents):
                self.env.action_space(a).seed(seed + i)
        return self._obs(obs), self.env.state().astype(np.float32)

    def step(self, actions: np.ndarray):
        """actions (N, act_dim), padded entries ignored. Returns obs, state, team reward, terminated, truncated."""
        acts = {a: actions[i, : self._act_dims[i]].astype(np.float32) for i, a in enumerate(self.agents)}
        obs, rew, term, trunc, _ = self.env.step(acts)
        self._record()
        a0 = self.agents[0]
        return self._obs(obs), self.env.state().astype(np.float32), float(rew[a0]), bool(term[a0]), bool(trunc[a0])

    def reference_returns(self):
        """No known random and optimal returns (envs/targets.py has them)."""
        return None

    def rng_state(self):
        """The generator behind reset(): its state as plain data, for checkpoints."""
        return self.env.single_agent_env.unwrapped.np_random.bit_generator.state

    def set_rng_state(self, state):
        self.env.single_agent_env.unwrapped.np_random.bit_generator.state = state

    def start_recording(self):
        """Record a frame after every reset and step from now on (needs render_mode="rgb_array")."""
        self._frames = []

    def _record(self):
        if self._frames is not None:
            self._frames.append(self.env.render())

    def save_recording(self, path: str) -> str:
        """Write the recorded frames to path + ".mp4" at the scenario's frame rate and stop recording."""
        import imageio.v2 as imageio

        fps = self.env.single_agent_env.metadata["render_fps"]
        imageio.mimwrite(path + ".mp4", self._frames, fps=fps, macro_block_size=1)
        self._frames = None
        return path + ".mp4"

    def close(self):
        self.env.close()
