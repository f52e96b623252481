import json
import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ("--total-timesteps 160 --max-episode-steps 80 --learning-starts 80 --eval-interval 160 --eval-episodes 1 "
        "--model-epochs 1 --model-batch-size 4 --seq-len 8 --imag-epochs 1 --imag-batch-size 1 --imag-horizon 3 "
        "--ppo-epochs 1 --ppo-minibatch-size 16 --hidden-dim 16 --deter-dim 16 --stoch-groups 2 --stoch-classes 4 "
        "--heads 2 --ff-dim 32 --cf-horizon 2")


def grid(tmp_path, *flags):
    return subprocess.run([sys.executable, os.path.join(ROOT, "benchmark.py"), "--runs-root", str(tmp_path / "runs"),
                           f"--extra={TINY}", "--cpus-per-run", "1", "--max-concurrent", "2", *flags],
                          capture_output=True, text=True, cwd=ROOT, timeout=900)


def test_grid_on_local_ray_table_retries_and_skips(tmp_path):
    name = f"test_grid_{os.getpid()}"
    results = os.path.join(ROOT, "benchmarks", "results", name)
    flags = ["--name", name, "--variants", "credit=macd,rmco", "--seeds", "1", "2"]
    try:
        out = grid(tmp_path, *flags)  # 2 variants x 2 seeds
        assert out.returncode == 0, out.stderr[-3000:]
        table = open(os.path.join(results, "table.md")).read()
        assert "| HalfCheetah/2x3 | credit-macd | 2 |" in table and "| HalfCheetah/2x3 | credit-rmco | 2 |" in table
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout[:7]
        assert table.count(f"| {head}") == 2  # the code column: the commit the runs recorded
        assert os.path.isfile(os.path.join(results, "HalfCheetah-2x3.png"))
        copied = sorted(os.listdir(os.path.join(results, "runs")))  # the finished runs' metrics, no checkpoints
        assert len(copied) == 4 and all(sorted(os.listdir(os.path.join(results, "runs", c))) == [
            "DONE", "args.json", "command.txt", "metrics.jsonl"] for c in copied)
        folders = sorted(os.listdir(tmp_path / "runs" / name))
        assert len(folders) == 4 and all(os.path.isfile(tmp_path / "runs" / name / f / "DONE") for f in folders)
        # the same grid again: every run is skipped, nothing new is written
        again = grid(tmp_path, *flags)
        assert again.returncode == 0 and "4 runs, 4 finished already (skipped)" in again.stdout
        assert all(len(os.listdir(tmp_path / "runs" / name / f)) == 2 for f in folders)  # DONE + one run directory
        assert "Ray" not in again.stderr  # nothing to launch: Ray is not even started
        # a new machine: runs/ is gone, the results folder is kept; the copies' DONE still mark the runs finished
        shutil.rmtree(tmp_path / "runs")
        kept = grid(tmp_path, *flags)
        assert kept.returncode == 0 and "4 runs, 4 finished already (skipped)" in kept.stdout
        assert not (tmp_path / "runs").exists() and "| HalfCheetah/2x3 | credit-rmco | 2 |" in kept.stdout
        bad_flags = ["--name", name + "_bad", "--variants", "cf_horizon=2,-1", "--seeds", "1", "--retries", "1"]
        # --report-only: the table of what has finished (nothing yet), no launch
        report = grid(tmp_path, *bad_flags, "--report-only")
        assert report.returncode == 0 and "Ray" not in report.stderr
        assert not (tmp_path / "runs" / (name + "_bad")).exists()
        assert "| HalfCheetah/2x3 | cf_horizon-2 | 0 |" in open(os.path.join(results + "_bad", "table.md")).read()
        # a run made to fail (--cf-horizon -1): retried once, then reported with its error, exit status 1
        bad = grid(tmp_path, *bad_flags)
        assert bad.returncode == 1
        assert "failed (exit 1), retrying: HalfCheetah/2x3 cf_horizon--1 seed 1" in bad.stdout
        bad_table = open(os.path.join(results + "_bad", "table.md")).read()
        assert "## Failed runs" in bad_table and "--cf-horizon must be >= 0" in bad_table
        assert "| HalfCheetah/2x3 | cf_horizon-2 | 1 |" in bad_table
    finally:
        shutil.rmtree(results, ignore_errors=True)
        shutil.rmtree(results + "_bad", ignore_errors=True)


@pytest.mark.parametrize("flags,message", [
    (["--script", "macd_atari"], "unknown --script 'macd_atari'"),
    (["--variants", "creditt=macd"], "variant key 'creditt' is not a flag of macd_mamujoco.py"),
    (["--env-ids", "HalfCheetah/3x2"], "--agent-conf '3x2' is not one of HalfCheetah's"),
    (["--grid", "/nonexistent.yaml"], "error:"),
])
def test_bad_grid_is_refused_before_ray_starts(tmp_path, flags, message):
    out = grid(tmp_path, *flags)
    assert out.returncode == 1 and message in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and not (tmp_path / "runs").exists()


def test_report_names_each_groups_code_and_marks_a_grid_that_mixes_commits(tmp_path, capsys):
    """The table's code column comes from the runs' args.json (every launch's commit, '+dirty', 'unrecorded' before
    the scripts recorded it), and a grid whose runs ran different code says so; the cost table sums each run's
    logged iterations once, with its threads and hardware."""
    sys.path.insert(0, ROOT)
    import benchmark

    def launch(commit, dirty=False, cpu=None):
        return {"commit": commit, "dirty": dirty, "threads": 1, "started": "2026-12-18T00:00:00Z"} | (
            {"cpu": cpu, "gpu": None} if cpu else {})
    g = benchmark.Grid(script="macd_mamujoco", results_dir=str(tmp_path / "results"), runs_root=str(tmp_path / "runs"))
    launches = {1: [launch("a" * 40)], 2: [launch("a" * 40, cpu="X"), launch("b" * 40, True, "Y")], 3: None}
    runs = []
    for seed, recorded in launches.items():
        folder = tmp_path / "runs" / "g" / f"HalfCheetah-2x3__default__{seed}"
        run_dir = folder / "run"
        run_dir.mkdir(parents=True)
        (run_dir / "args.json").write_text(json.dumps({"seed": seed} | ({"launches": recorded} if recorded else {})))
        # iterations of 1800 s and 3600 s, the second logged twice (a resumed run redid it; its first copy not counted)
        rows = [{"global_step": 5, "time/model_s": 600, "time/ppo_s": 1200}, {"global_step": 10, "time/model_s": 1800},
                {"global_step": 10, "time/model_s": 3000, "time/ppo_s": 600},
                {"global_step": 10, "eval/episodic_return": seed}]
        (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        (folder / "DONE").write_text("done\n")
        runs.append({"env": "HalfCheetah/2x3", "variant": "default", "seed": seed, "folder": str(folder)})
    assert benchmark.run_code(str(runs[0]["folder"]) + "/run") == "aaaaaaa"
    assert benchmark.run_code(str(runs[1]["folder"]) + "/run") == "aaaaaaa/bbbbbbb+dirty"
    benchmark.report(g, "g", runs, [])
    table = (tmp_path / "results" / "g" / "table.md").read_text()
    assert "| HalfCheetah/2x3 | default | 3 | 2 |" in table
    assert "| aaaaaaa, aaaaaaa/bbbbbbb+dirty, unrecorded |" in table and "**Mixed code**" in table
    assert "ran different code" in capsys.readouterr().err
    assert "| HalfCheetah-2x3__default__1 | 1.50 | 2 | 1 | unrecorded |" in table  # (1800 + 3600) s
    assert "| HalfCheetah-2x3__default__2 | 1.50 | 2 | 1 | X / Y |" in table
    assert "| HalfCheetah-2x3__default__3 | 1.50 | 2 | unrecorded | unrecorded |" in table
    for seed in (2, 3):  # one commit: no mark
        shutil.rmtree(tmp_path / "results" / "g" / "runs" / f"HalfCheetah-2x3__default__{seed}")
    benchmark.report(g, "g", runs[:1], [])
    assert "Mixed code" not in (tmp_path / "results" / "g" / "table.md").read_text()
