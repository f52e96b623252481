import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_bench_train_quick_measures_every_phase_of_every_case():
    """The harness's smoke test (its figures are printed, never asserted: these machines are noisy)."""
    out = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "bench_train.py"), "--quick"],
                         capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = [line.split("|")[1:-1] for line in out.stdout.splitlines() if line.startswith("| mamujoco:")
            or line.startswith("| smac:")]
    assert [r[0].strip() for r in rows] == ["mamujoco:HalfCheetah/2x3:macd:1", "mamujoco:HalfCheetah/2x3:macd:8",
                                            "mamujoco:HalfCheetah/2x3:rmco:8", "smac:3m:macd:8"]
    assert all(len(r) == 11 and float(r[2]) > 0 for r in rows)  # the matmul peak of each case's own process
    assert "matmul peak measured in each case's" in out.stdout and "100k env steps" in out.stdout


def test_gpu_check_dry_run_runs_every_step_on_the_cpu(tmp_path):
    """benchmarks/gpu_check.sh --dry-run: the GPU check's steps at tiny sizes, CPU against CPU."""
    out = subprocess.run(["bash", os.path.join(ROOT, "benchmarks", "gpu_check.sh"), "--dry-run", "--out",
                          str(tmp_path)], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert out.returncode == 0, (out.stdout + out.stderr)[-2000:]
    files = {p.name for p in tmp_path.iterdir()}
    assert {"nvidia-smi.txt", "agreement.txt", "bench_train.txt", "metrics.jsonl", "args.json"} <= files
    assert "agreement: within fp32 rounding" in (tmp_path / "agreement.txt").read_text()
    assert "| mamujoco:HalfCheetah/2x3:macd:1 |" in (tmp_path / "bench_train.txt").read_text()
    assert '"eval/episodic_return"' in (tmp_path / "metrics.jsonl").read_text()


def test_targets_fixed_policies_bracket_random_play():
    """The yardstick for the continuous task's first evaluations: the optimum scores 1, standing still about random
    play (0), and one constant step for every agent, whatever it observes, below random play."""
    out = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "targets_fixed_policies.py"),
                          "--agent-conf", "4x2", "--episodes", "16"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    scores = {line.split(":")[0]: float(line.rsplit(" ", 1)[1]) for line in out.stdout.splitlines()}
    assert scores["straight at the target (the optimum)"] == 1.0
    assert abs(scores["stand still (a = 0)"]) < 0.1
    assert scores["one constant full step (a = (1, 1, ...))"] < -0.2


def test_bench_train_baseline_imports_the_other_checkouts_scripts(tmp_path):
    """--code (what --baseline runs) must time the other checkout's scripts, not this one's: a script there that
    fails on import must fail the case."""
    (tmp_path / "macd_mamujoco.py").write_text("raise SystemExit('the other checkout was imported')\n")
    out = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "bench_train.py"), "--case",
                          "mamujoco:HalfCheetah/2x3:macd:1", "--code", str(tmp_path)], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode != 0 and "the other checkout was imported" in out.stderr


def test_bench_train_repeats_interleave_the_checkouts_and_take_ratios_within_rounds():
    """--repeats 2 with a baseline: rows alternate this checkout / the baseline, and one ratio line per case gives
    the median of the 2 rounds' ratios."""
    out = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "bench_train.py"), "--quick", "--cases",
                          "mamujoco:HalfCheetah/2x3:rmco:8", "--repeats", "2", "--baseline", ROOT],
                         capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = [line.split("|")[1].strip() for line in out.stdout.splitlines() if line.startswith("| mamujoco:")]
    case = "mamujoco:HalfCheetah/2x3:rmco:8"
    assert rows == [case, f"{case} ({ROOT})"] * 2
    ratios = [line for line in out.stdout.splitlines() if line.startswith(f"{case} against {ROOT}")]
    assert len(ratios) == 1 and "median of 2 rounds" in ratios[0]


def test_bench_train_flags_set_the_measured_configuration_and_its_schedule():
    """--flags reach the script's Args: the iteration is scaled to the flags' schedule (7 model updates, 3 x 2 PPO
    phases, and with --cf-every imag-epoch 3 credit phases; the defaults are 100, 5 x 5 and 5 x 5), at the small
    networks they ask for."""
    flags = "--hidden-dim 16 --deter-dim 16 --stoch-groups 4 --stoch-classes 4 --heads 2 --ff-dim 32 " \
            "--model-epochs 7 --imag-epochs 3 --ppo-epochs 2 --imag-batch-size 1 --cf-every imag-epoch"
    out = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "bench_train.py"), "--case",
                          "mamujoco:HalfCheetah/2x3:macd:2", f"--flags={flags}", "--model-updates", "2",
                          "--imag-batch-size", "1", "--collect-steps", "10"], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["iteration_s"]["model"] == pytest.approx(7 * r["model_update_ms"] / 1000)
    assert r["iteration_s"]["credit"] == pytest.approx(3 * r["credit_ms"] / 1000)
    assert r["iteration_s"]["ppo"] == pytest.approx(3 * 2 * r["ppo_ms"] / 1000)


def test_bench_rollout_times_one_chunk_and_the_parts():
    """bench_rollout.py's smoke test: one HalfCheetah chunk of this checkout (seconds, as JSON), and --parts' lines."""
    script = os.path.join(ROOT, "benchmarks", "bench_rollout.py")
    out = subprocess.run([sys.executable, script, "--case", "mamujoco:HalfCheetah/2x3", "--code", ROOT],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert json.loads(out.stdout.strip().splitlines()[-1]) > 0
    out = subprocess.run([sys.executable, script, "--parts"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.count("latent sample, Gumbel-max") == 2 and out.stdout.count("scaled_dot_product_attention") == 2


def test_model_credit_true_credit_by_hand():
    """The known answer the model's credit is measured against: agent 0 at 0 with its target at 0.5 moves a full
    step (0.25) towards it, so its credit is -0.25 - (-0.5) = 0.25; at 0.9 the box clips the step to 0.1 (credit
    0.1); the lazy agent 1 gets exactly 0 whatever it does."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import torch
    from model_credit import true_credit
    import macd_mamujoco as macd
    pos, goal = torch.tensor([[[0.0], [0.5]], [[0.9], [0.5]]]), torch.tensor([[[0.5], [0.0]], [[1.0], [0.0]]])
    first = macd.coalition_actions(torch.ones(2, 2, 1), macd.macd_coalitions(2)[0], 0.0)
    assert torch.allclose(true_credit(pos, goal, first, active=1), torch.tensor([[0.25, 0.0], [0.1, 0.0]]))


def test_model_credit_action_correlation_by_hand():
    """A lazy agent (2) that copies working agent 0's first entry and working agent 1's second: its correlations
    with (agent 0, agent 1) are (1, ~0) on entry 0 and (~0, 1) on entry 1, mean ~0.5 in each part; with the second
    negated, ~0. Episode starts (first = 1) are left out: there the copies are made to disagree."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import numpy as np
    from model_credit import action_correlation
    act = np.random.default_rng(0).normal(size=(2000, 3, 2))
    act[:, 0, 1] = act[:, 0, 0] + 0.1 * act[:, 0, 1]  # agent 0's entries move together: only the same entry counts
    act[:, 2, 0], act[:, 2, 1] = act[:, 0, 0], act[:, 1, 1]
    first = np.zeros(2000)
    first[::10] = 1
    act[::10, 2] = -act[::10, :2].sum(1)  # would lower the correlation if the episode starts were counted
    assert np.allclose(action_correlation(act, first, active=2), 0.5, atol=0.05)
    assert len(action_correlation(act, first, active=2, parts=4)) == 4
    act[:, 2, 1] = -act[:, 1, 1]
    assert np.allclose(action_correlation(act, first, active=2), 0.0, atol=0.05)


def test_model_credit_episode_share_by_hand():
    """Working agent 0 plays 1, 3 in the first episode and 5 in the second: episode means 2 and 5 about the overall
    3, so the share between episodes is (2 * 1 + 4) / 3 over the variance 8 / 3, 0.75; lazy agent 1 holds 7, then -1:
    share 1. The rows that start an episode (first = 1, no action) are left out, though they would change both."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import numpy as np
    from model_credit import episode_share
    act = np.array([[100, 100], [1, 7], [3, 7], [-100, 100], [5, -1]], float)[:, :, None]  # (T, N, A = 1)
    first = np.array([1, 0, 0, 1, 0], float)
    assert np.allclose(episode_share(act, first, active=1), (0.75, 1.0))


def test_random_actions_held_per_episode_put_that_share_of_their_variance_between_episodes():
    """fill_replay's episode = e: about a share e of every agent's action variance lies between episodes (clipping
    takes a little off); without it, about the 1/25 of actions drawn afresh in 25-step episodes."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import macd_mamujoco
    from envs.targets import Targets
    from model_credit import episode_share
    from time_iteration import fill_replay

    env, args = Targets("4x2+2"), macd_mamujoco.Args(learning_starts=2500)
    for episode, low, high in ((0.45, 0.36, 0.52), (0.0, 0.0, 0.09)):
        replay = fill_replay(macd_mamujoco, args, env, np.random.default_rng(0), episode=episode)[0]
        shares = episode_share(replay.data["prev_act"][:replay.size], replay.data["first"][:replay.size], env.active)
        assert all(low < s < high for s in shares), (episode, shares)


def test_model_credit_prints_a_row_per_update_count_and_refuses_bad_input():
    script = os.path.join(ROOT, "benchmarks", "model_credit.py")
    out = subprocess.run([sys.executable, script, "--updates", "0", "3", "--data-steps", "60", "--draws", "2",
                          "--hidden-dim", "16", "--deter-dim", "16", "--ff-dim", "32"], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = [line.split("|")[1:-1] for line in out.stdout.splitlines() if line[:3] in ("| 0", "| 3")]
    assert [r[0].strip() for r in rows] == ["0", "3"] and all(len(r) == 9 for r in rows)
    assert float(rows[0][2]) == 0.0  # the reward head starts at zero: no credit before the first update
    bad = subprocess.run([sys.executable, script, "--updates", "5", "1"], capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "ascending --updates" in bad.stderr and "Traceback" not in bad.stderr


def test_model_credit_random_actions_with_a_common_part_correlate_as_asked():
    """--common-actions c: every agent's random action shares a part u, so a lazy agent's correlates with a working
    agent's by about c."""
    script = os.path.join(ROOT, "benchmarks", "model_credit.py")
    out = subprocess.run([sys.executable, script, "--updates", "0", "--data-steps", "1000", "--draws", "1",
                          "--common-actions", "0.5", "--hidden-dim", "16", "--deter-dim", "16", "--ff-dim", "32"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    corr = [float(x) for x in out.stdout.split("correlation per fifth ")[1].split(")")[0].split()]
    assert len(corr) == 5 and all(0.42 < x < 0.56 for x in corr), corr


def test_random_actions_with_a_floor_never_come_near_the_default_action():
    """fill_replay's floor f: every entry of every random action has magnitude in [f, 1] (of the box's half-width),
    both signs alike; without it, uniform actions reach the centre."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import macd_mamujoco
    from envs.targets import Targets
    from time_iteration import fill_replay

    env, args = Targets("4x2+2"), macd_mamujoco.Args(learning_starts=400)
    for floor in (0.5, 0.0):
        replay = fill_replay(macd_mamujoco, args, env, np.random.default_rng(0), floor=floor)[0]
        a = replay.data["prev_act"][:replay.size][replay.data["first"][:replay.size] == 0]
        assert len(a) >= 380 and (np.abs(a).min() >= 0.5) == (floor == 0.5) and np.abs(a).max() <= 1
        assert abs((a > 0).mean() - 0.5) < 0.05


def test_model_credit_puts_back_the_branch_agents_own_latent_only():
    """OwnLatentPutBack: branch i+1's agent i reads branch 0's latent, every other entry its own branch's; a critic
    of agent 0's h alone then gives branch 1 the value of branch 0 and branch 2 its own."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    from model_credit import OwnLatentPutBack

    class Probe:
        def value(self, h, z):
            return h[..., 0, 0] + 10 * z[..., 1, 0]  # agent 0's h and agent 1's z
    h = torch.arange(3.0).view(1, 3, 1, 1).expand(1, 3, 2, 1)  # branch k: every latent k
    v = OwnLatentPutBack(Probe()).value(h, h.clone())
    assert v.tolist() == [[0 + 10 * 0, 0 + 10 * 1, 2 + 10 * 0]]  # branch 1: agent 0 put back; branch 2: agent 1
    assert h[0, :, :, 0].tolist() == [[0, 0], [1, 1], [2, 2]]  # its inputs untouched


def test_model_credit_reads_a_runs_checkpoint_and_decomposes_its_credit(tmp_path):
    """--run: the model and replay of a Targets run (--save-model), then Eq. 9 in full and without the bootstrap,
    and the replay's cross-agent action correlation; a directory without a checkpoint is refused in one line."""
    tiny = ["--hidden-dim", "16", "--deter-dim", "16", "--stoch-groups", "4", "--stoch-classes", "4", "--ff-dim",
            "32", "--comm-layers", "1", "--heads", "2"]
    run = subprocess.run([sys.executable, os.path.join(ROOT, "macd_mamujoco.py"), "--scenario", "Targets",
                          "--agent-conf", "2x2+1", "--total-timesteps", "100", "--learning-starts", "50",
                          "--train-every", "50", "--eval-interval", "100", "--eval-episodes", "1", "--seq-len", "8",
                          "--model-epochs", "2", "--model-batch-size", "4", "--imag-epochs", "1", "--imag-batch-size",
                          "2", "--imag-horizon", "3", "--ppo-epochs", "1", "--ppo-minibatch-size", "16",
                          "--cf-horizon", "2", "--save-model", "--runs-dir", str(tmp_path), *tiny],
                         capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    (run_dir,) = tmp_path.iterdir()
    script = os.path.join(ROOT, "benchmarks", "model_credit.py")
    out = subprocess.run([sys.executable, script, "--run", str(run_dir), "--updates", "0", "--draws", "2"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "the replay (100 steps; trained on all but the oldest 0)" in out.stdout and "| 0 |" in out.stdout
    assert "H_c = 2, in full: lazy / working" in out.stdout and "H_c = 2, rewards alone: lazy / working" in out.stdout
    assert "H_c = 2, each agent's own latent put back before V: lazy / working" in out.stdout
    assert len(out.stdout.split("mean correlation per fifth, oldest first): ")[1].splitlines()[0].split()) == 5
    shares = out.stdout.split("between episodes: working agents ")[1].splitlines()[0].split(", lazy ")
    assert all(0 <= float(s) <= 1 for s in shares)
    empty = subprocess.run([sys.executable, script, "--run", str(tmp_path)], capture_output=True, text=True,
                           timeout=120)
    assert empty.returncode != 0 and "Traceback" not in empty.stderr and "args.json" in empty.stderr
