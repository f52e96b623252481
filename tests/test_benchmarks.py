import json
import os
import subprocess
import sys

import pytest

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
    assert all(len(r) == 10 for r in rows)
    assert "matmul peak fp32" in out.stdout and "100k env steps" in out.stdout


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
