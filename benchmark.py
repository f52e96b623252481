"""An experiment grid of either script on Ray: locally by default, on a Ray cluster with --address.

    python benchmark.py --script macd_mamujoco --env-ids HalfCheetah/2x3 --variants "credit=macd,rmco;cf_horizon=1,8" \
        --seeds 1 2 3 --extra="--total-timesteps 100000"
    python benchmark.py --grid grid.yaml --address auto

Every run is a subprocess of the script exactly as a user types it (nothing in the scripts knows about Ray), with
--save-model, in its own folder runs/<grid>/<env>__<variant>__<seed>/ holding the usual run directory. A failed run
is retried --retries times (resuming from its checkpoint) and then reported with its last error lines; launching
the same grid again skips the finished runs and resumes the unfinished ones. At the end, a table of the final
metric per (env, variant), mean and 95% interval over seeds, plot.py's figures and a copy of the finished runs'
metrics go to benchmarks/results/<grid>/ (--results-dir). A run whose copy there is marked finished (DONE) counts as
finished even where runs/ is gone (a new machine, a committed results/ folder): it is skipped and stays in the table.
A grid file (YAML or JSON) has the same keys as the flags: script, env_ids, variants ({flag: [values]}), seeds,
extra, name.
"""
import ast
import itertools
import json
import os
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass, field, replace

import numpy as np
import tyro

import plot

ROOT = os.path.dirname(os.path.abspath(__file__))
SCRIPTS = ("macd_mamujoco", "macd_smac")


@dataclass
class Grid:
    script: str = "macd_mamujoco"
    """the script of every run: macd_mamujoco or macd_smac"""
    env_ids: list[str] = field(default_factory=lambda: ["HalfCheetah/2x3"])
    """MaMuJoCo scenario/agent_conf, or SMAC map names (SMAX; backend/map for another backend: targets/4x5)"""
    variants: str = "credit=macd"
    """flag=value,value;flag=value,...: every combination is one variant"""
    seeds: list[int] = field(default_factory=lambda: [1, 2, 3])
    """seeds of every (env, variant)"""
    extra: str = ""
    """flags passed to every run, before the variant's (which win): --extra="--total-timesteps 50000" (with "=")"""
    grid: str | None = None
    """a YAML or JSON file with the keys above (it replaces them)"""
    name: str | None = None
    """the grid's name: runs/<name>/ and benchmarks/results/<name>/ (default: from the script and the variants)"""
    metric: str | None = None
    """the final metric of the table and figures (default: eval/episodic_return; eval/win_rate for macd_smac)"""
    address: str | None = None
    """an existing Ray cluster ("auto", or "ray://host:10001"); none: a local Ray on this machine"""
    results_dir: str = "benchmarks/results"
    """where <name>/ goes: the table, the figures and a copy of each finished run's metrics (results/ to commit)"""
    runs_root: str = "runs"
    """where runs/<grid>/ goes; on a cluster, a folder that every node and this machine share (NFS, ...)"""
    cpus_per_run: float = 2.0
    """Ray CPUs per run (also its torch / OpenMP threads)"""
    gpus_per_run: float = 0.0
    """Ray GPUs per run (fractions share a GPU); > 0 adds --cuda, 0 --no-cuda"""
    max_concurrent: int = 1
    """runs at the same time at most"""
    retries: int = 1
    """attempts after a failed one"""
    report_only: bool = False
    """write the table and figures of the runs finished so far, and launch nothing"""


def parse_variants(text: str) -> dict:
    out = {}
    for part in filter(None, (p.strip() for p in text.split(";"))):
        flag, _, values = part.partition("=")
        if not values:
            raise ValueError(f"--variants part {part!r} is not flag=value,value")
        out[flag.strip().replace("-", "_")] = [v.strip() for v in values.split(",")]
    return out


def script_flags(script: str) -> set:
    """The fields of the script's Args, read from its source (no import of torch)."""
    tree = ast.parse(open(os.path.join(ROOT, script + ".py")).read())
    args = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Args")
    return {n.target.id for n in args.body if isinstance(n, ast.AnnAssign)}


def env_flags(script: str, env_id: str) -> list[str]:
    """The flags of one env id; ValueError (one line) for an env the script cannot run."""
    if script == "macd_mamujoco":
        from envs.mamujoco import check_env_args

        scenario, _, conf = env_id.partition("/")
        check_env_args(scenario, conf, 0)
        return ["--scenario", scenario, "--agent-conf", conf]
    from envs.smac import check_env_args

    backend, _, map_name = env_id.rpartition("/")  # "2s3z" (smax) or "backend/map", e.g. "targets/4x5"
    check_env_args(map_name, backend or "smax")
    return ["--map-name", map_name] + (["--backend", backend] if backend else [])


def plan(g: Grid) -> list[dict]:
    """Every run of the grid: its key, folder and command; ValueError (one line) for a bad grid."""
    if g.script not in SCRIPTS:
        raise ValueError(f"unknown --script {g.script!r}; choose from {', '.join(SCRIPTS)}")
    variants = parse_variants(g.variants) if isinstance(g.variants, str) else {
        k.replace("-", "_"): [str(v) for v in vs] for k, vs in g.variants.items()}
    unknown = sorted(set(variants) - script_flags(g.script))
    if unknown:
        raise ValueError(f"variant key {unknown[0]!r} is not a flag of {g.script}.py")
    envs = {env_id: env_flags(g.script, env_id) for env_id in g.env_ids}
    name = g.name or f"{g.script}__{'_'.join(variants) or 'default'}"
    runs, code = [], checkout_code()
    for env_id, combo, seed in itertools.product(envs, itertools.product(*variants.values()), g.seeds):
        tag = "_".join(f"{k}-{v}" for k, v in zip(variants, combo)) or "default"
        folder = os.path.join(os.path.abspath(g.runs_root), name, f"{env_id.replace('/', '-')}__{tag}__{seed}")
        flags = [f for k, v in zip(variants, combo) for f in (f"--{k.replace('_', '-')}", v)]
        # on a cluster the workers run the copy of this folder that Ray ships to them, with their own python
        command = [sys.executable if g.address is None else "python", g.script + ".py", *shlex.split(g.extra),
                   *envs[env_id], *flags, "--seed", str(seed), "--exp-name", tag, "--runs-dir", folder, "--save-model"]
        command.append("--cuda" if g.gpus_per_run > 0 else "--no-cuda")  # a run uses a GPU only if Ray gave it one
        runs.append({"env": env_id, "variant": tag, "seed": seed, "folder": folder, "command": command,
                     "cwd": ROOT if g.address is None else None, "code": code})
    return runs


def checkout_code() -> dict:
    """This checkout's commit and whether its tracked files differ from it, for the scripts to record where a Ray
    worker's copy has no .git (MACD_COMMIT, MACD_DIRTY; empty outside a checkout)."""
    def git(*cmd):
        out = subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True)
        return out.stdout.strip() if out.returncode == 0 else None
    commit, status = git("rev-parse", "HEAD"), git("status", "--porcelain", "--untracked-files=no")
    return {} if commit is None else {"MACD_COMMIT": commit, "MACD_DIRTY": str(int(status != ""))}


def run_code(run_dir: str) -> str:
    """The code a run ran, from its args.json: the short commit of each launch ('+dirty': tracked files differed
    from it), joined by '/' where a resumed run's launches differ; 'unrecorded' for runs from before the scripts
    recorded it."""
    with open(os.path.join(run_dir, "args.json")) as f:
        launches = json.load(f).get("launches", [])
    codes = [(x["commit"] or "unknown")[:7] + ("+dirty" if x["dirty"] else "") for x in launches]
    return "/".join(dict.fromkeys(codes)) or "unrecorded"


def run_cost(run_dir: str) -> str:
    """A row of the cost table: the training hours of the run's logged iterations (the sum of metrics.jsonl's time/*
    keys, each iteration once: a resumed run's redone iteration replaces the first; env steps, evaluations and an
    iteration cut off by a stop are not in it), their count, and its launches' threads and hardware ('unrecorded'
    before the scripts recorded it)."""
    seconds = {}
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        for row in map(json.loads, f):
            if any(k.startswith("time/") for k in row):
                seconds[row["global_step"]] = sum(v for k, v in row.items() if k.startswith("time/"))
    with open(os.path.join(run_dir, "args.json")) as f:
        launches = json.load(f).get("launches", [])
    threads = "/".join(dict.fromkeys(str(x["threads"]) for x in launches)) or "unrecorded"
    hardware = " / ".join(dict.fromkeys(", ".join(filter(None, (x.get("cpu"), x.get("gpu")))) or "unrecorded"
                                        for x in launches)) or "unrecorded"
    return f"| {sum(seconds.values()) / 3600:.2f} | {len(seconds)} | {threads} | {hardware} |"


def run_directory(folder: str) -> str | None:
    """The run directory the script made in `folder` (the newest, if an attempt left several)."""
    dirs = [os.path.join(folder, d) for d in os.listdir(folder)] if os.path.isdir(folder) else []
    dirs = [d for d in dirs if os.path.isfile(os.path.join(d, "args.json"))]
    return max(dirs, key=os.path.getmtime) if dirs else None


def results_copy(g: Grid, name: str, run: dict) -> str:
    """Where report() copies the run's small files: <results_dir>/<name>/runs/<run folder's name>/."""
    return os.path.join(ROOT, g.results_dir, name, "runs", os.path.basename(run["folder"]))


def finished(g: Grid, name: str, run: dict) -> bool:
    """Whether the run has finished: its folder in runs/, or its copy in the results folder, holds DONE."""
    return any(os.path.isfile(os.path.join(d, "DONE")) for d in (run["folder"], results_copy(g, name, run)))


def attempt(run: dict, threads: int) -> tuple[int, str]:
    """One attempt of a run (in a Ray worker): resumes from the run's checkpoint when there is one. Returns the
    exit status and the last lines of its standard error."""
    previous = run_directory(run["folder"])
    command = run["command"]
    if previous and os.path.isfile(os.path.join(previous, "checkpoint.pt")):
        command = command[:2] + ["--resume", previous]
    os.makedirs(run["folder"], exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads), **run["code"])
    out = subprocess.run(command, capture_output=True, text=True, cwd=run["cwd"], env=env)
    if out.returncode == 0:
        with open(os.path.join(run["folder"], "DONE"), "w") as f:
            f.write(shlex.join(command) + "\n")
    return out.returncode, "\n".join(out.stderr.strip().splitlines()[-5:])


def launch(g: Grid, runs: list[dict]) -> list[dict]:
    """Runs every unfinished run on Ray, at most max_concurrent at once; returns the failed ones."""
    import ray

    runtime_env = {"working_dir": ROOT, "excludes": ["runs/", "results/", "benchmarks/results/", ".git/"]}
    ray.init(address=g.address, runtime_env=runtime_env if g.address else None, log_to_driver=False,
             include_dashboard=False, **({} if g.address else {"num_cpus": max(g.cpus_per_run * g.max_concurrent, 1)}))
    task = ray.remote(attempt).options(num_cpus=g.cpus_per_run, num_gpus=g.gpus_per_run)
    threads = max(1, int(g.cpus_per_run))
    todo = [(run, 0) for run in sorted(runs, key=lambda r: r["seed"])]  # seed 1 of every variant first
    pending, failed = {}, []
    while todo or pending:
        while todo and len(pending) < g.max_concurrent:
            run, tries = todo.pop(0)
            pending[task.remote(run, threads)] = (run, tries)
        (ref,), _ = ray.wait(list(pending), num_returns=1)
        run, tries = pending.pop(ref)
        code, err = ray.get(ref)
        label = f"{run['env']} {run['variant']} seed {run['seed']}"
        if code == 0:
            print(f"done: {label}", flush=True)
        elif tries < g.retries:
            print(f"failed (exit {code}), retrying: {label}", flush=True)
            todo.append((run, tries + 1))
        else:
            failed.append(run | {"code": code, "error": err})
    ray.shutdown()
    return failed


def report(g: Grid, name: str, runs: list[dict], failed: list[dict]):
    """Under <results_dir>/<name>/: the table of final metrics, plot.py's figures, and the small files of every
    finished run (args.json, command.txt, metrics.jsonl, eval_only.jsonl, state_error.csv, DONE; no checkpoints) in
    runs/. The table and figures hold every finished run, copied now or in an earlier report."""
    metric = g.metric or ("eval/win_rate" if g.script == "macd_smac" else "eval/episodic_return")
    out_dir = os.path.join(ROOT, g.results_dir, name)
    copies = {}  # folder -> its copy of the run directory, for every finished run
    for run in runs:
        run_dir, copy = run_directory(run["folder"]), results_copy(g, name, run)
        if run_dir and os.path.isfile(os.path.join(run["folder"], "DONE")):
            os.makedirs(copy, exist_ok=True)
            for f in ("args.json", "command.txt", "metrics.jsonl", "eval_only.jsonl", "state_error.csv"):
                if os.path.isfile(os.path.join(run_dir, f)):
                    shutil.copy(os.path.join(run_dir, f), copy)
            shutil.copy(os.path.join(run["folder"], "DONE"), copy)
        if finished(g, name, run):
            copies[run["folder"]] = copy
    os.makedirs(out_dir, exist_ok=True)
    lines = [f"# {name}", "", f"`{metric}` at the end of each run: mean and 95% t interval over seeds.", "",
             "| env | variant | seeds | final | 95% CI | code |", "| --- | --- | --- | --- | --- | --- |"]
    codes = {folder: run_code(copy) for folder, copy in copies.items()}
    for (env_id, variant), group in itertools.groupby(runs, key=lambda r: (r["env"], r["variant"])):
        finals, group_codes = [], []
        for run in group:
            if run["folder"] in copies:
                finals += list(plot.read_run(copies[run["folder"]], metric)[2][-1:])  # the last value, if any
                group_codes.append(codes[run["folder"]])
        if finals:
            mean, ci = plot.mean_and_ci(np.array(finals)[:, None])
            interval = f"{ci[0]:.3g}" if len(finals) > 1 else "one seed: none"
            lines.append(f"| {env_id} | {variant} | {len(finals)} | {mean[0]:.4g} | {interval} | "
                         f"{', '.join(dict.fromkeys(group_codes))} |")
        else:
            lines.append(f"| {env_id} | {variant} | 0 | | | |")
    mixed = sorted(set(codes.values()))
    if len(mixed) > 1 or any("/" in c or "dirty" in c for c in mixed):
        lines += ["", f"**Mixed code**: these runs ran {', '.join(mixed)}; compare them only where the code is "
                      "one commit (or say why the difference cannot change the runs)."]
        print(f"warning: the grid's runs ran different code: {', '.join(mixed)}", file=sys.stderr)
    for env_id in dict.fromkeys(r["env"] for r in runs):
        dirs = [copies[r["folder"]] for r in runs if r["env"] == env_id and r["folder"] in copies]
        if dirs:
            figure = os.path.join(out_dir, f"{env_id.replace('/', '-')}.png")
            try:
                plot.main(plot.Plot(runs=dirs, metric=metric, group_by=["exp-name"], out=figure, title=env_id))
                lines += ["", f"![{env_id}]({os.path.basename(figure)})"]
            except ValueError as e:
                lines += ["", f"no figure for {env_id}: {e}"]
    if copies:
        lines += ["", "## Cost of each run", "", "| run | training hours | iterations | threads | hardware |",
                  "| --- | --- | --- | --- | --- |"]
        lines += [f"| {os.path.basename(folder)} {run_cost(copy)}" for folder, copy in copies.items()]
    if failed:
        lines += ["", "## Failed runs", ""]
        for run in failed:
            lines += [f"- {run['env']} {run['variant']} seed {run['seed']}: exit {run['code']}", "", "```",
                      run["error"], "```"]
    with open(os.path.join(out_dir, "table.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def main(g: Grid) -> int:
    if g.grid:
        with open(g.grid) as f:
            text = f.read()
        if g.grid.endswith((".yaml", ".yml")):
            import yaml

            spec = yaml.safe_load(text)
        else:
            spec = json.loads(text)
        unknown = sorted(set(spec) - {"script", "env_ids", "variants", "seeds", "extra", "name", "metric"})
        if unknown:
            raise ValueError(f"{g.grid}: unknown key {unknown[0]!r}")
        g = replace(g, **spec)
    runs = plan(g)
    name = os.path.basename(os.path.dirname(runs[0]["folder"]))
    done = [r for r in runs if finished(g, name, r)]
    print(f"grid {name}: {len(runs)} runs, {len(done)} finished already (skipped)", flush=True)
    failed = launch(g, [r for r in runs if r not in done]) if len(done) < len(runs) and not g.report_only else []
    report(g, name, runs, failed)
    return 1 if failed else 0


if __name__ == "__main__":
    try:
        sys.exit(main(tyro.cli(Grid)))
    except (ValueError, OSError) as e:
        sys.exit(f"error: {e}")
