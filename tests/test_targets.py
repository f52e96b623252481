"""The known-answer tasks (envs/targets.py): their answers by hand, and short learning runs of both scripts that a
broken credit rule or a flipped advantage fails."""
import itertools
import json
import os
import re
import shlex
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from envs.mamujoco import make_env as make_mamujoco_env  # noqa: E402
from envs.smac import make_env as make_smac_env  # noqa: E402
from envs.targets import STEP, DiscreteTargets, Targets, normalized_return, parse_conf  # noqa: E402


def test_conf_parsing_and_errors():
    assert parse_conf("4x2", "--agent-conf") == (4, 2, 0) and parse_conf("8x5+2", "--map-name") == (8, 5, 2)
    for bad in ("4", "0x2", "4x2+", "4x2-1", "x2"):
        with pytest.raises(ValueError, match="is not NxA or NxA.L"):
            parse_conf(bad, "--agent-conf")
    with pytest.raises(ValueError, match="Targets draws no video"):
        make_mamujoco_env("Targets", "2x2", render_mode="rgb_array")


def test_continuous_targets_dynamics_reward_and_lazy_agents():
    env = make_mamujoco_env("Targets", "2x2+1")
    assert (env.n_agents, env.obs_dim, env.act_dim, env.state_dim, env.max_steps) == (3, 4, 2, 12, 25)
    obs, state = env.reset(seed=3)
    assert np.array_equal(obs[:, :2], env.pos.astype(np.float32)) and np.array_equal(obs[:, 2:], env.goal.astype(np.float32))
    assert np.array_equal(state, obs.flatten()) and np.array_equal(state[env.obs_index], obs)
    pos, lazy = env.pos.copy(), env.pos[2].copy()
    a = np.array([[1.0, -0.5], [0.2, 0.0], [1.0, 1.0]], np.float32)
    obs, state, r, term, trunc = env.step(a)
    expected = np.clip(pos[:2] + STEP * a[:2], -1, 1)
    assert np.allclose(env.pos[:2], expected) and np.array_equal(env.pos[2], lazy)  # the lazy agent never moves
    assert r == pytest.approx(-np.linalg.norm(expected - env.goal[:2], axis=-1).mean())  # lazy agent: no term
    assert not term and not trunc
    for _ in range(24):
        *_, term, trunc = env.step(a)
    assert trunc and not term


def test_continuous_references_optimum_by_hand_and_random_by_simulation():
    env = Targets("1x1", max_episode_steps=4)  # one agent, one dimension
    env.reset(seed=0)
    goal, start = env.goal.copy(), env.pos.copy()
    # optimum: straight at the target at full speed, then stay: distance max(0, d - k STEP) after step k
    d = abs(goal - start).item()
    assert env.references[1] == pytest.approx(-sum(max(0.0, d - k * STEP) for k in range(1, 5)))
    # uniform random actions: the per-episode Monte-Carlo estimate against an independent one
    rng, total = np.random.default_rng(1), 0.0
    for _ in range(4000):
        p = start.copy()
        for _ in range(4):
            p = np.clip(p + STEP * rng.uniform(-1, 1, p.shape), -1, 1)
            total -= abs(p - goal).item()
    assert env.references[0] == pytest.approx(total / 4000, abs=0.06)
    assert env.references[0] < env.references[1]


def test_normalized_return_is_zero_for_random_and_one_for_the_optimum():
    refs = [(-10.0, -2.0), (-6.0, -1.0)]
    assert normalized_return([-10.0, -6.0], refs) == 0.0 and normalized_return([-2.0, -1.0], refs) == 1.0
    assert normalized_return([-6.0, -3.5], refs) == pytest.approx((-9.5 + 16) / 13)
    env = Targets("2x2")  # the optimal policy, played in the env, scores 1
    returns, references = [], []
    for seed in range(3):
        env.reset(seed=seed)
        references.append(env.reference_returns())
        total = 0.0
        for _ in range(env.max_steps):
            total += env.step(np.clip((env.goal - env.pos) / STEP, -1, 1))[2]
        returns.append(total)
    assert normalized_return(returns, references) == pytest.approx(1.0)


def test_discrete_targets():
    env = make_smac_env("3x4+1", "targets", seed=0)
    assert isinstance(env, DiscreteTargets) and (env.n_agents, env.n_actions, env.obs_dim) == (4, 4, 8)
    obs, state, avail = env.reset()
    target = env.target.copy()
    assert avail.all() and np.array_equal(obs[:, :4].argmax(-1), target) and np.array_equal(state, obs.flatten())
    lazy_cell = env.cell[3]
    actions = target.copy()
    actions[1] = (actions[1] + 1) % 4  # agent 1 misses; the lazy agent 3's action does not count
    actions[3] = (actions[3] + 1) % 4
    obs, _, _, r, term, trunc, won = env.step(actions)
    assert r == pytest.approx(2 / 3) and not term and not trunc and not won
    assert np.array_equal(obs[:3, 4:].argmax(-1), actions[:3]) and obs[3, 4:].argmax() == lazy_cell  # the cells
    assert np.array_equal(env.target, target)  # drawn per episode
    assert env.reference_returns() == (25 / 4, 25.0)
    with pytest.raises(ValueError, match="--map-name '3' is not NxA"):
        make_smac_env("3", "targets")


# --- learning: short runs that a broken learner fails ------------------------------------------------------------
def learning_runs(runs, metric="eval/normalized_return", env=None):
    """Train on the grid file's small known-answer settings (results/known_answer/*.yaml) for a short budget, the
    runs side by side, each (tmp_path, script, *flags) on one thread; return each run's last evaluation's
    normalised return. `env`: variables set for the runs (default: one thread)."""
    env = dict(os.environ, **(env or {"OMP_NUM_THREADS": "1"}))  # float sums depend on the thread count
    logs = [tmp_path.with_suffix(".stderr") for tmp_path, *_ in runs]  # files: a full pipe would stall a run
    procs = []
    for (tmp_path, script, *flags), log in zip(runs, logs):
        with log.open("w") as err:  # the child keeps its own copy of the handle
            procs.append(subprocess.Popen([sys.executable, os.path.join(ROOT, script), "--runs-dir", str(tmp_path),
                                           *flags], stdout=subprocess.DEVNULL, stderr=err, cwd=ROOT, env=env))
    scores = []
    for (tmp_path, *_), proc, log in zip(runs, procs, logs):
        proc.wait(timeout=900)
        assert proc.returncode == 0, log.read_text()[-3000:]
        (run_dir,) = tmp_path.iterdir()
        rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
        scores.append([r for r in rows if metric in r][-1][metric])
    return scores


def readme_learning_check(readme: str):
    """README's learning check: the variables in front of its command, the command's words, and the sets of figures
    its text states per seed ("`--seed 1`: 0.76, `--seed 3`: 0.93"; a seed named again starts the next set, the
    course another CPU takes under the same variables)."""
    section = readme.split("**Learning check**", 1)[1].split("\n## ", 1)[0]
    prose, block = section.split("```", 2)[:2]
    words = shlex.split(block.replace("\\\n", " "))
    variables = dict(w.split("=", 1) for w in itertools.takewhile(lambda w: re.fullmatch(r"[A-Z_]+=\S*", w), words))
    figure_sets = []
    for seed, value in re.findall(r"`--seed (\d+)`: (-?\d+\.\d+)", prose):
        if not figure_sets or seed in figure_sets[-1]:
            figure_sets.append({})
        figure_sets[-1][seed] = float(value)
    return variables, words[len(variables):], figure_sets


def test_readme_learning_check_gives_the_figures_it_states_and_learns(tmp_path):
    """README's learning check exactly as written (2 agents, 3 actions, 1000 env steps, about a minute a seed, the
    seeds side by side), for each seed whose figure README states: the run is deterministic once its variables pin
    the arithmetic, so its greedy normalised returns must be one of the stated sets of figures to the rounding of two
    decimals (README gives a second set for the one CPU seen so far on which the variables do not pin the course);
    a changed random stream matches neither and names the documents to update. And the greedy MACD policy must be well
    above random (0): with the advantages' sign flipped, or each agent given the other's advantage, it is not
    (docs/known_answer.md)."""
    with open(os.path.join(ROOT, "README.md")) as f:
        variables, (python, script, *flags), figure_sets = readme_learning_check(f.read())
    assert python == "python" and script == "macd_smac.py" and flags[-2] == "--seed", flags[-2:]
    assert variables.get("OMP_NUM_THREADS") == "1" and figure_sets and len(figure_sets[0]) >= 2, (variables,
                                                                                                   figure_sets)
    assert all(figures.keys() == figure_sets[0].keys() for figures in figure_sets), figure_sets
    seeds = list(figure_sets[0])
    runs = [(tmp_path / seed, script, *flags[:-2], "--seed", seed) for seed in seeds]  # both cores, one each
    scores = dict(zip(seeds, learning_runs(runs, "eval/greedy_normalized_return", variables)))
    now = {seed: round(score, 4) for seed, score in scores.items()}
    (args,) = (tmp_path / seeds[0]).glob("*/args.json")
    cpu = json.loads(args.read_text())["launches"][-1]["cpu"]  # as the run recorded it
    assert any(all(abs(scores[seed] - figures[seed]) <= 0.005 + 1e-9 for seed in seeds) for figures in figure_sets), (
        f"README's learning check states {figure_sets} and now gives {now} on {cpu}: update its figures in "
        "README.md and the planted-bug table of docs/known_answer.md that compares with them")
    assert np.mean(list(scores.values())) > 0.5, scores


def test_continuous_targets_run_logs_normalized_return_and_lazy_credit(tmp_path):
    """A tiny Targets 2x2+1 run of macd_mamujoco.py: the evaluation's normalised return and every agent's credit,
    the lazy one included, reach metrics.jsonl."""
    tiny = ["--scenario", "Targets", "--agent-conf", "2x2+1", "--total-timesteps", "100", "--learning-starts", "50",
            "--eval-interval", "50", "--eval-episodes", "2", "--model-epochs", "2", "--model-batch-size", "4",
            "--seq-len", "8", "--imag-epochs", "1", "--imag-batch-size", "2", "--imag-horizon", "3", "--ppo-epochs", "1",
            "--hidden-dim", "32", "--deter-dim", "32", "--stoch-groups", "4", "--stoch-classes", "4", "--heads", "2",
            "--ff-dim", "64", "--cf-horizon", "2"]
    (score,) = learning_runs([(tmp_path, "macd_mamujoco.py", *tiny)])
    assert -3 < score < 1.5
    (run_dir,) = tmp_path.iterdir()
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    updates = [r for r in rows if "credit/abs_adv_agent2" in r]
    assert [r["global_step"] for r in updates] == [50, 75] and json.loads((run_dir / "args.json").read_text())[
        "max_episode_steps"] == 25
