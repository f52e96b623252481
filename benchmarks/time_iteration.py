"""Times one training iteration of Algorithm 1 (after one real episode) at a script's settings, by phase.

    python benchmarks/time_iteration.py macd_mamujoco [any flags of that script, e.g. --cf-horizon 1]
    python benchmarks/time_iteration.py macd_smac --map-name 2s3z

The replay buffer is filled with `--learning-starts` steps of uniformly random (available) actions in the real
environment; then one model learning phase and one policy learning phase run, as after every episode.
Prints seconds per phase (world-model update, imagination, counterfactual rollouts, PPO updates) and peak memory.
"""
import importlib
import os
import resource
import sys
import time

import numpy as np
import torch
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def fill_replay(macd, args, env, rng, common: float = 0.0, floor: float = 0.0, episode: float = 0.0):
    """A replay buffer with max(--learning-starts, --seq-len) steps of uniformly random (available) actions; returns
    it and the env steps per second of that collection. common = c > 0 (continuous): each agent's action is
    sqrt(c) u + sqrt(1 - c) u_i, clipped to the box, with u a draw that all agents share (correlation about c);
    floor = f > 0: each entry's magnitude uniform in [f, 1] of the box's half-width instead, its sign at random, so
    that no action comes near the centre (the zero of Eq. 9's default action); episode = e > 0: each agent's action
    is sqrt(e) m_i + sqrt(1 - e) u_i, clipped, with m_i a uniform draw of agent i's own held for a whole episode
    (about a share e of an action's variance lies between episodes, as a policy's response to an observation that
    does not change within an episode puts it)."""
    discrete = hasattr(env, "noop_action")
    held = {}

    def new_episode():  # the episode's m_i (only drawn for episode > 0: other fills keep their random stream)
        held["m"] = rng.uniform(env.act_low, env.act_high) if episode else None

    def random_action(avail):
        if discrete:
            return np.eye(env.act_dim, dtype=np.float32)[[rng.choice(np.flatnonzero(row)) for row in avail]]
        u = rng.uniform(env.act_low, env.act_high)
        if floor:
            u = np.sign(u) * (floor * env.act_high + (1 - floor) * np.abs(u))
        if episode:
            u = np.clip(episode ** 0.5 * held["m"] + (1 - episode) ** 0.5 * u, env.act_low, env.act_high)
        if common:
            u = np.clip(common ** 0.5 * rng.uniform(env.act_low[0], env.act_high[0]) + (1 - common) ** 0.5 * u,
                        env.act_low, env.act_high)
        return u.astype(np.float32) * env.act_mask

    replay = macd.Replay(args.buffer_size, env.n_agents, env.obs_dim, env.act_dim, env.state_dim)
    zero = np.zeros((env.n_agents, env.act_dim), np.float32)
    first_step = dict(prev_act=zero, reward=0.0, cont=1.0, first=1.0)
    obs, state, *avail = env.reset() if discrete else env.reset(seed=args.seed)
    new_episode()
    replay.add(obs=obs, state=state, **first_step, **({"avail": avail[0]} if discrete else {}))
    t0 = time.perf_counter()
    for _ in range(max(args.learning_starts, args.seq_len)):
        action = random_action(avail[0] if discrete else None)
        out = env.step(action.argmax(-1) if discrete else action)
        obs, state, reward, terminated, truncated = (out[0], out[1], *out[3:6]) if discrete else out
        avail = [out[2]] if discrete else []
        replay.add(obs=obs, state=state, prev_act=action, reward=reward, cont=float(not terminated), first=0.0,
                   **({"avail": avail[0]} if discrete else {}))
        if terminated or truncated:
            obs, state, *avail = env.reset() if discrete else env.reset()
            new_episode()
            replay.add(obs=obs, state=state, **first_step, **({"avail": avail[0]} if discrete else {}))
    return replay, replay.size / (time.perf_counter() - t0)


if __name__ == "__main__":
    if len(sys.argv) < 2 or sys.argv[1] not in ("macd_mamujoco", "macd_smac"):
        sys.exit("usage: python benchmarks/time_iteration.py {macd_mamujoco,macd_smac} [flags of that script]")
    macd = importlib.import_module(sys.argv[1])
    args = tyro.cli(macd.Args, args=sys.argv[2:])
    try:
        macd.check_args(args)
    except ValueError as e:
        sys.exit(f"error: {e}")
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    if sys.argv[1] == "macd_smac":
        env = macd.make_env(args.map_name, args.backend, args.seed)
    else:
        env = macd.make_env(args.scenario, args.agent_conf, args.agent_obsk, args.max_episode_steps)
    replay, collect_sps = fill_replay(macd, args, env, rng)
    learner = macd.Learner(args, env, torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu"))
    times = {}
    with macd.timed(times, "model"):
        learner.train_model(replay, rng)
    learner.train_policy(replay, rng, times)
    total = sum(times.values())
    print(f"{sys.argv[1]} {' '.join(sys.argv[2:])}  (torch {torch.__version__}, {torch.get_num_threads()} threads)")
    print(f"random-action collection: {collect_sps:.0f} env steps/s")
    for phase, s in times.items():
        print(f"{phase:>15}: {s:8.1f} s  {100 * s / total:5.1f} %")
    print(f"{'iteration':>15}: {total:8.1f} s   peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GB")
