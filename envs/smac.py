"""SMAC maps as arrays with a fixed agent axis N, from one of two backends.

- `smax` (default): JaxMARL's SMAX with its heuristic enemy, jitted on the CPU. Installable with pip.
- `sc2`: oxwhirl's SMAC on StarCraft II (`smac.env.StarCraft2Env`), difficulty "7" as in the paper's baselines.
- `targets`: the known-answer task of envs/targets.py (map names "NxA" or "NxA+L"), no battles.

Per step: observations (N, obs_dim), the global state, available actions (N, n_actions), the team reward,
terminated (the battle ended), truncated (the time limit), and whether the battle was won.
"""
import os

import numpy as np

from envs.targets import DiscreteTargets, parse_conf

PAPER_MAPS = ["2s3z", "3s_vs_4z", "MMM", "3s5z", "3s_vs_5z", "5m_vs_6m"]  # Table 1


def smax_maps() -> list[str]:
    from jaxmarl.environments.smax.smax_env import MAP_NAME_TO_SCENARIO

    return sorted(MAP_NAME_TO_SCENARIO)


def _import_smax():
    """Import JaxMARL (it prints two lines about optional submodules, harmless) and register 3s_vs_4z."""
    import jax
    import jax.numpy as jnp
    import jaxmarl
    from jaxmarl.environments.smax import smax_env

    if "3s_vs_4z" not in smax_env.MAP_NAME_TO_SCENARIO:  # absent from SMAX: 3 stalkers (type 2) vs 4 zealots (type 3)
        smax_env.register_scenario("3s_vs_4z", smax_env.Scenario(jnp.array([2, 2, 2, 3, 3, 3, 3], dtype=jnp.uint8),
                                                                 3, 4, False, False))
    return jax, jnp, jaxmarl, smax_env


def check_env_args(map_name: str, backend: str) -> None:
    """Raise ValueError (one line) for a map the backend cannot run, or a backend that is not installed."""
    if backend == "smax":
        try:
            _import_smax()
        except ImportError:
            raise ValueError("the smax backend needs JaxMARL: pip install -r requirements.txt") from None
        if map_name == "MMM":
            raise ValueError("MMM needs a medivac, which SMAX lacks; use --backend sc2 with StarCraft II for MMM")
        if map_name not in smax_maps():
            raise ValueError(f"unknown --map-name {map_name!r} for smax; choose from {', '.join(smax_maps())}")
    elif backend == "sc2":
        try:
            from smac.env import StarCraft2Env  # noqa: F401
        except ImportError:
            raise ValueError("the sc2 backend needs oxwhirl's SMAC (pip install git+https://github.com/oxwhirl/smac.git;"
                             " the registry's 'smac' is an unrelated optimiser) and StarCraft II with the SMAC maps "
                             "(SC2PATH)") from None
        sc2path = os.environ.get("SC2PATH", os.path.expanduser("~/StarCraftII"))
        if not os.path.isdir(sc2path):
            raise ValueError(f"the sc2 backend needs StarCraft II at $SC2PATH (looked in {sc2path}); see "
                             "https://github.com/oxwhirl/smac#installing-starcraft-ii")
    elif backend == "targets":
        parse_conf(map_name, "--map-name")
    else:
        raise ValueError(f"unknown --backend {backend!r}; choose from smax, sc2, targets")


class SMAX:
    """JaxMARL's HeuristicEnemySMAX without auto-reset (so the last observation of an episode is kept)."""

    def __init__(self, map_name: str, seed: int = 0):
        jax, jnp, jaxmarl, smax_env = _import_smax()
        env = jaxmarl.make("HeuristicEnemySMAX", scenario=smax_env.map_name_to_scenario(map_name))
        self.n_agents = env.num_agents
        self.n_actions = env.action_space(env.agents[0]).n
        self.act_dim = self.n_actions  # actions enter the world model one-hot
        self.noop_action = env.num_movement_actions - 1  # "stop", available to every unit, dead ones included
        self.first_attack = env.num_movement_actions  # actions: 4 moves, stop, then one attack per enemy
        self.max_steps = env.max_steps
        n_allies = env.num_allies

        def arrays(obs, state):
            avail = env.get_avail_actions(state)
            alive = state.state.unit_alive
            won = ~alive[n_allies:].any() & alive[:n_allies].any()
            ended = ~alive[n_allies:].any() | ~alive[:n_allies].any()
            return (jnp.stack([obs[a] for a in env.agents]), obs["world_state"],
                    jnp.stack([avail[a] for a in env.agents]), won, ended)

        def reset(key):
            obs, state = env.reset(key)
            return state, arrays(obs, state)

        def step(key, state, actions):
            obs, state, reward, _, _ = env.step_env(key, state, {a: actions[i] for i, a in enumerate(env.agents)})
            return state, reward[env.agents[0]], state.state.step, arrays(obs, state)

        self._reset, self._step = jax.jit(reset), jax.jit(step)
        self._split = jax.jit(lambda k: jax.random.split(k))
        self._key, self._jnp = jax.random.PRNGKey(seed), jnp
        self._state, self._env, self._steps = None, env, None  # _steps: a list while recording
        self.obs_dim = env.observation_space(env.agents[0]).shape[0]
        self.obs_mask, self.obs_index = np.ones((self.n_agents, self.obs_dim), np.float32), None  # no obs -> state map
        obs, state, _ = self.reset()  # compiles reset
        self.state_dim = state.shape[0]
        self.step(np.full(self.n_agents, self.noop_action))  # compiles step twice: SMAX has a weak-typed field
        self.step(np.full(self.n_agents, self.noop_action))
        self._key = jax.random.PRNGKey(seed)

    def _next_key(self):
        self._key, key = self._split(self._key)
        return key

    def reset(self):
        self._state, (obs, state, avail, _, _) = self._reset(self._next_key())
        self._record()
        return np.array(obs, np.float32), np.array(state, np.float32), np.array(avail, np.float32)

    def step(self, actions: np.ndarray):
        self._state, reward, t, (obs, state, avail, won, ended) = self._step(self._next_key(), self._state,
                                                                             np.asarray(actions, np.int32))
        self._record()
        terminated = bool(ended)
        truncated = not terminated and int(t) >= self.max_steps
        return (np.array(obs, np.float32), np.array(state, np.float32), np.array(avail, np.float32),
                float(reward), terminated, truncated, bool(won))

    def start_recording(self):
        """Record every step from now on for JaxMARL's visualizer."""
        self._steps = []

    def _record(self):
        if self._steps is not None:  # the visualizer's frame: (key, simulator state, every unit's last attack)
            sim = self._state.state
            self._steps.append((None, sim, dict(zip(self._env.all_agents, np.asarray(sim.prev_attack_actions)))))

    def save_recording(self, path: str) -> str:
        """Draw the recorded steps with JaxMARL's SMAXVisualizer to path + ".gif", one frame per step, and stop
        recording. (Its own expansion into the simulator's sub-steps re-runs SMAX unjitted: 7 s per step here.)"""
        import matplotlib

        matplotlib.use("Agg")
        matplotlib.rcParams["animation.writer"] = "pillow"
        import matplotlib.pyplot as plt
        from jaxmarl.viz.visualizer import SMAXVisualizer

        viz = SMAXVisualizer(self._env, self._steps)
        viz.have_expanded = True
        viz.animate(save_fname=path + ".gif", view=False)
        plt.close("all")
        self._steps = None
        return path + ".gif"

    def reference_returns(self):
        """No known random and optimal returns (envs/targets.py has them)."""
        return None

    def rng_state(self):
        """The JAX key behind reset() and step(), as plain data, for checkpoints."""
        return np.asarray(self._key).tolist()

    def set_rng_state(self, state):
        self._key = self._jnp.asarray(np.array(state, np.uint32))

    def close(self):
        pass


class StarCraft2:
    """oxwhirl's StarCraft2Env (SMAC). A time-limit end is a truncation (info["episode_limit"])."""

    def __init__(self, map_name: str, seed: int = 0):
        from smac.env import StarCraft2Env

        self.env = StarCraft2Env(map_name=map_name, difficulty="7", seed=seed)
        info = self.env.get_env_info()
        self.n_agents, self.n_actions = info["n_agents"], info["n_actions"]
        self.act_dim = self.n_actions  # actions enter the world model one-hot
        self.obs_dim, self.state_dim, self.max_steps = info["obs_shape"], info["state_shape"], info["episode_limit"]
        self.obs_mask, self.obs_index = np.ones((self.n_agents, self.obs_dim), np.float32), None  # no obs -> state map
        self.noop_action = 0  # SMAC's no-op, available to dead units only; alive units use stop (1)
        self.first_attack = 6  # actions: no-op, stop, 4 moves, then one attack per enemy

    def _arrays(self):
        return (np.asarray(self.env.get_obs(), np.float32), np.asarray(self.env.get_state(), np.float32),
                np.asarray(self.env.get_avail_actions(), np.float32))

    def reset(self):
        self.env.reset()
        return self._arrays()

    def step(self, actions: np.ndarray):
        reward, ended, info = self.env.step([int(a) for a in actions])
        truncated = bool(info.get("episode_limit", False))
        return (*self._arrays(), float(reward), ended and not truncated, truncated, bool(info.get("battle_won", False)))

    def reference_returns(self):
        return None

    def rng_state(self):
        """StarCraft II's own randomness cannot be saved: resumed sc2 runs are not bit-reproducible."""
        return None

    def set_rng_state(self, state):
        pass

    def close(self):
        self.env.close()


def make_env(map_name: str, backend: str = "smax", seed: int = 0):
    check_env_args(map_name, backend)
    return {"smax": SMAX, "sc2": StarCraft2, "targets": DiscreteTargets}[backend](map_name, seed)
