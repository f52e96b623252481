"""Learning curves from run directories: the mean over seeds and its 95% confidence band, grouped by a flag.

    python plot.py runs/* --metric eval/episodic_return --group-by credit --out credit.png
    python plot.py runs/* --metric eval/episodic_return --group-by credit world-model --window 6000

Each run directory holds args.json and metrics.jsonl as the scripts write them. Runs are grouped by the values of
the --group-by flags in their args.json; within a group each run is interpolated linearly onto a common grid of env
steps (where all of the group's runs have data), and the band is the 95% Student-t interval of the mean over the
runs. Prints one line per group: runs, and the mean and interval at the last common step (with --window W: of each
run's mean over its own points in the last W env steps of that range). Beside them, the robust statistics of
Agarwal et al. (2021, rliable) over the same per-run scores: each group's interquartile mean with its 95% stratified-
bootstrap interval, and for each pair of groups the probability of improvement P(X > Y), the chance that a run of X
scores above a run of Y (ties count half), with its bootstrap interval. With --metric state_error,
the curves are each run's state_error.csv (Fig. 5b: global-state error against the imagination horizon). With
--eval-only, the per-run score is its final checkpoint's evaluation instead (eval_only.jsonl). With --per-agent, the
metric is a prefix and each agent i gets a panel of <metric><i> (credit/snr_agent -> credit/snr_agent0, ...); on the
known-answer tasks the lazy agents' panels are marked. Each run is drawn as a thin line beside its group's mean;
--group-by method names the groups as the paper does (MACD, MACD-RMCO, MACD-DIDE, ...). --published draws published
points (results/published_points.csv) beside the curves; --marl-eval writes the runs in marl-eval's JSON instead.

    python plot.py runs/Targets_4x2+2__* --metric credit/snr_agent --per-agent --group-by credit
    python plot.py results/paper_round2/fig4_credit_chc/runs/* --metric eval/episodic_return --group-by method \
        --published results/published_points.csv
    python plot.py results/paper_round2/fig4_credit_chc/runs/* --marl-eval results/paper_round2/marl_eval_fig4.json
"""
import itertools
import json
import math
import os
import sys
import warnings
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
import tyro

from envs.targets import parse_conf

# two-sided 95% quantiles of Student's t for 1..30 degrees of freedom; 1.96 beyond
T95 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
       2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042]

STATE_ERROR = {"state_error": "mse", "state_error_nmse": "nmse"}  # --metric -> its column of state_error.csv


@dataclass
class Plot:
    runs: Annotated[list[str], tyro.conf.Positional] = field(default_factory=list)
    """run directories (runs/<run_name>)"""
    metric: str = "charts/episodic_return"
    """the metrics.jsonl key to draw; keys joined by + draw their sum in each row that has them all (the training
    time of an iteration: time/model_s+time/imagination_s+time/counterfactual_s+time/ppo_s); or state_error /
    state_error_nmse (each run's state_error.csv, Fig. 5b: raw or normalised by the variance of the scored states)"""
    group_by: list[str] = field(default_factory=list)
    """the flags whose values group the runs (e.g. credit, or credit world-model); none: by experiment name"""
    out: str = "plot.png"
    """the PNG to write"""
    points: int = 100
    """grid points of each curve"""
    title: str | None = None
    """the figure title (default: the metric)"""
    at: list[float] = field(default_factory=list)
    """also print each group's mean and interval at these x values (env steps, or horizons for state_error)"""
    window: float = 0
    """the printed summary per run: the mean of its points in the last this many env steps of the common range, a
    steadier final score than one evaluation (0: the curve's value at the last common step)"""
    eval_only: bool = False
    """the printed summary per run: the metric in the last row of its eval_only.jsonl, the evaluation of its final
    checkpoint (`--resume <run_dir> --eval-only`), for runs whose metrics end before their budget does"""
    bootstrap_reps: int = 10000
    """resamples of the stratified bootstrap behind the robust statistics (rliable's default: 50000)"""
    per_agent: bool = False
    """--metric is a prefix: one panel per agent i of <metric><i>, e.g. credit/snr_agent, credit/abs_adv_agent"""
    published: str | None = None
    """a CSV of published points (env_id, metric, steps, value, source, setting), e.g. results/published_points.csv:
    those of the runs' task and --metric are drawn as marked points beside the curves and printed with their setting"""
    marl_eval: str | None = None
    """write the runs to this file in marl-eval's JSON format instead of drawing them (export_marl_eval)"""


CREDIT_NAMES = {"macd": "MACD", "rmco": "MACD-RMCO", "coma": "MACD-COMA", "shapley": "MACD-Shapley"}


def method_name(args: dict) -> str:
    """The paper's name of a run's method (Sec. 4.2): MACD, MACD-RMCO, MACD-COMA, MACD-Shapley, and -DIDE after it
    for the local-observation world model (MACD-DIDE)."""
    return CREDIT_NAMES[args["credit"]] + ("-DIDE" if args["world_model"] == "dide" else "")


def run_label(args: dict, group_by: list[str]) -> str:
    """A run's group: the values of the --group-by flags ('method': the paper's name of the method)."""
    keys = [flag.replace("-", "_") for flag in group_by or ["exp-name"]]
    return ", ".join(method_name(args) if key == "method" else f"{key}={args[key]}" for key in keys)


def task_id(args: dict) -> str:
    """The run's task as benchmark.py names it: scenario/agent_conf (MaMuJoCo), the map (SMAX), backend/map else."""
    if "scenario" in args:
        return f"{args['scenario']}/{args['agent_conf']}"
    return args["map_name"] if args["backend"] == "smax" else f"{args['backend']}/{args['map_name']}"


def read_run(run_dir: str, metric: str):
    """The run's args and its (x, value) points: env steps and the metric, or horizons and the state error."""
    with open(os.path.join(run_dir, "args.json")) as f:
        args = json.load(f)
    if metric in STATE_ERROR:
        with open(os.path.join(run_dir, "state_error.csv")) as f:
            header = f.readline().strip().split(",")
        table = np.loadtxt(os.path.join(run_dir, "state_error.csv"), delimiter=",", skiprows=1, ndmin=2)
        return args, table[:, 0], table[:, header.index(STATE_ERROR[metric])]
    steps, values, keys = [], [], metric.split("+")
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        for line in f:
            row = json.loads(line)
            if all(key in row for key in keys):
                # a run killed (not stopped) and resumed redoes the steps after its last checkpoint: the later
                # launch's rows replace the earlier ones, so the steps stay increasing
                while steps and steps[-1] >= row["global_step"]:
                    del steps[-1], values[-1]
                steps.append(row["global_step"])
                values.append(sum(row[key] for key in keys))
    return args, np.array(steps, float), np.array(values, float)


def read_eval_only(run_dir: str, metric: str) -> float:
    """The metric in the last row of the run's eval_only.jsonl (written by `--resume <run_dir> --eval-only`)."""
    path = os.path.join(run_dir, "eval_only.jsonl")
    if not os.path.exists(path):
        raise ValueError(f"{run_dir} has no eval_only.jsonl: run `--resume {run_dir} --eval-only` first")
    with open(path) as f:
        rows = [json.loads(line) for line in f if line.strip()]
    if not rows or metric not in rows[-1]:
        raise ValueError(f"{path} has no {metric!r} in its last row")
    return rows[-1][metric]


def mean_and_ci(curves: np.ndarray):
    """Mean over the rows and the half-width of its 95% t interval (0 for a single run)."""
    n = len(curves)
    if n == 1:
        return curves[0], np.zeros(curves.shape[1])
    t = T95[n - 2] if n - 1 <= len(T95) else 1.96
    return curves.mean(0), t * curves.std(0, ddof=1) / math.sqrt(n)


def robust_statistics(finals: dict[str, np.ndarray], reps: int) -> list[str]:
    """rliable on the per-run scores of the groups with two runs or more: the interquartile mean (the mean of the
    middle 50% of the runs) and the probability of improvement, each with its 95% stratified-bootstrap interval
    (percentile method, fixed generator: the same numbers on every call). Each pair is written with the group of the
    higher mean first; P(Y > X) = 1 - P(X > Y)."""
    from rliable import library as rly
    from rliable import metrics

    warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)  # arch's, on rliable's own call
    scores = {label: v[:, None] for label, v in finals.items() if len(v) > 1}  # (runs, 1 task)
    iqm, iqm_ci = rly.get_interval_estimates(scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=reps,
                                             random_state=np.random.RandomState(0))
    lines = [f"{label}: IQM {iqm[label][0]:.4g} [{iqm_ci[label][0, 0]:.4g}, {iqm_ci[label][1, 0]:.4g}]"
             for label in scores]
    pairs = [(x, y) if scores[x].mean() >= scores[y].mean() else (y, x) for x, y in itertools.combinations(scores, 2)]
    poi, poi_ci = rly.get_interval_estimates({pair: [scores[pair[0]], scores[pair[1]]] for pair in pairs},
                                             metrics.probability_of_improvement, reps=reps,
                                             random_state=np.random.RandomState(0))
    for x, y in pairs:
        lo, hi = poi_ci[x, y].ravel()
        lines.append(f"P({x} > {y}) = {poi[x, y]:.2f} [{lo:.2f}, {hi:.2f}]")
    return lines


def load_groups(p: Plot, metric: str):
    """The runs' curves of `metric` grouped by the --group-by flags, their final checkpoints' scores (--eval-only),
    and the args of the first run."""
    groups, evaluated, first = {}, {}, None  # group -> its runs' curves, and their final checkpoints' scores
    for run_dir in p.runs:
        try:
            args, steps, values = read_run(run_dir, metric)
        except (OSError, ValueError) as e:
            raise ValueError(f"{run_dir} is not a readable run directory ({type(e).__name__})") from None
        if len(steps) == 0:
            raise ValueError(f"{run_dir}/metrics.jsonl has no {metric!r}")
        for key in [flag.replace("-", "_") for flag in p.group_by or ["exp-name"]]:
            if key not in args and key != "method":
                raise ValueError(f"--group-by {key.replace('_', '-')!r} is not a flag of {run_dir}")
        label = run_label(args, p.group_by)
        groups.setdefault(label, []).append((steps, values))
        first = first or args
        if p.eval_only:
            evaluated.setdefault(label, []).append(read_eval_only(run_dir, metric))
    if not groups:
        raise ValueError("no run directories given")
    return groups, evaluated, first


def agent_metrics(p: Plot) -> list[str]:
    """--per-agent: <metric><i> for every agent i that the first run's metrics.jsonl has."""
    if not p.runs:
        raise ValueError("no run directories given")
    found = set()
    try:
        with open(os.path.join(p.runs[0], "metrics.jsonl")) as f:
            for line in f:
                found |= {int(k[len(p.metric):]) for k in json.loads(line) if k.startswith(p.metric)
                          and k[len(p.metric):].isdigit()}
    except (OSError, ValueError) as e:
        raise ValueError(f"{p.runs[0]} is not a readable run directory ({type(e).__name__})") from None
    if not found:
        raise ValueError(f"{p.runs[0]}/metrics.jsonl has no {p.metric!r}<i> (--per-agent takes a prefix, e.g. "
                         "credit/snr_agent)")
    return [f"{p.metric}{i}" for i in sorted(found)]


def lazy_agents(args: dict) -> range:
    """The lazy agents of a known-answer task ("NxA+L": the last L), none elsewhere."""
    conf = args.get("agent_conf") if args.get("scenario") == "Targets" else (
        args.get("map_name") if args.get("backend") == "targets" else None)
    if conf is None:
        return range(0)
    n, _, lazy = parse_conf(conf, "agent conf")
    return range(n, n + lazy)


def draw(ax, p: Plot, metric: str, groups: dict, evaluated: dict, xlabel: str):
    """One panel: each group's mean over its runs with the 95% band; prints the summary lines of the metric and
    returns the per-run scores they summarise."""
    finals = {}  # group -> the per-run scores summarised below
    for label, runs in sorted(groups.items()):
        lo, hi = max(s[0] for s, _ in runs), min(s[-1] for s, _ in runs)
        grid = np.linspace(lo, hi, p.points) if hi > lo else np.array([hi])
        curves = np.stack([np.interp(grid, s, v) for s, v in runs])
        mean, ci = mean_and_ci(curves)
        (line,) = ax.plot(grid, mean, label=f"{label} ({len(runs)})")
        ax.fill_between(grid, mean - ci, mean + ci, alpha=0.2)
        for curve in curves:  # each run beside the mean: with 3-5 seeds the band alone spans most of the axis
            ax.plot(grid, curve, color=line.get_color(), lw=0.6, alpha=0.4)
        where, finals[label] = f"at {xlabel} {int(grid[-1])}", curves[:, -1]
        if p.window:
            where = f"mean over {xlabel} {int(hi - p.window)}-{int(hi)}"
            inside = [v[(s >= hi - p.window) & (s <= hi)] for s, v in runs]
            if min(map(len, inside)) == 0:
                raise ValueError(f"--window {p.window:g}: a run of {label} has no point in {where}")
            finals[label] = np.array([x.mean() for x in inside])
        if p.eval_only:
            where, finals[label] = "of the final checkpoint (eval_only.jsonl)", np.array(evaluated[label])
        (m,), (c,) = mean_and_ci(finals[label][:, None])
        interval = f" +- {c:.4g}" if len(runs) > 1 else " (one run: no interval)"
        print(f"{label}: {len(runs)} runs, {metric} {where}: {m:.4g}{interval}")
        for x in p.at:
            (m,), (c,) = mean_and_ci(np.stack([np.interp([x], s, v) for s, v in runs]))
            interval = f" +- {c:.4g}" if len(runs) > 1 else ""
            print(f"{label}: {len(runs)} runs, {metric} at {xlabel} {x:g}: {m:.4g}{interval}")
    return finals


def published_points(path: str, task: str, metric: str) -> list[dict]:
    """The rows of a published-points CSV for this task (the map alone for SMAX/SMAC runs: Table 1 of the paper is
    StarCraft II's) and metric."""
    import csv

    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise ValueError(f"--published {path}: {e.strerror}") from None
    need = {"env_id", "metric", "steps", "value", "source", "setting"}
    if rows and not need <= rows[0].keys():
        raise ValueError(f"--published {path}: needs the columns {', '.join(sorted(need))}")
    return [r | {"steps": float(r["steps"]), "value": float(r["value"])} for r in rows
            if r["env_id"] in (task, task.split("/")[-1]) and r["metric"] == metric]


def draw_published(ax, points: list[dict], last_step: float) -> bool:
    """The published points as black marks, one marker per source, named in the legend, which goes beside the axes
    so that it hides no mark; those beyond 2.1 times the runs' last step are printed only (they would squeeze the
    curves). True if any mark was drawn (and the legend placed)."""
    markers = dict(zip(dict.fromkeys(r["source"] for r in points), "os^vDP*X"))
    for r in points:
        off = r["steps"] > 2.1 * last_step
        print(f"published: {r['source']} {r['value']:.4g} at {int(r['steps'])} ({r['setting']})"
              + (" (off the axis)" if off else ""))
    drawn = False
    for source, marker in markers.items():
        shown = [r for r in points if r["source"] == source and r["steps"] <= 2.1 * last_step]
        if shown:
            ax.plot([r["steps"] for r in shown], [r["value"] for r in shown], marker, color="black", ms=6, mfc="none",
                    label=f"{source}, published")
            drawn = True
    if drawn:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1))
    return drawn


MARL_EVAL = {"return": "episodic_return", "win_rate": "win_rate", "normalized_return": "normalized_return",
             "greedy_return": "greedy_episodic_return", "greedy_win_rate": "greedy_win_rate"}  # name -> eval/<key>


def export_marl_eval(p: Plot) -> dict:
    """The runs in marl-eval's raw-data layout: {environment: {task: {algorithm: {run: {step_k: {step_count, metric:
    [value]}, absolute_metrics: {metric: [value]}}}}}}. The algorithm is the --group-by label (default: the paper's
    name of the method), the run 'seed_<seed>', a step each evaluation. A metric's list holds one value, the mean over
    that evaluation's episodes (the runs keep no per-episode values; marl-eval takes one value per step). The absolute
    metrics are those of the final checkpoint's evaluation (eval_only.jsonl) where the run has one, else of its last
    evaluation: not marl-eval's 10x re-evaluation of the best policy."""
    data = {}
    for run_dir in p.runs:
        try:
            with open(os.path.join(run_dir, "args.json")) as f:
                args = json.load(f)
            with open(os.path.join(run_dir, "metrics.jsonl")) as f:
                rows = [json.loads(line) for line in f if line.strip()]
        except (OSError, ValueError) as e:
            raise ValueError(f"{run_dir} is not a readable run directory ({type(e).__name__})") from None
        evals = {}  # step -> the evaluation's metrics; a resumed run's later rows replace the earlier ones
        for row in rows:
            if "eval/episodic_return" in row:
                evals[row["global_step"]] = {name: [row[f"eval/{key}"]] for name, key in MARL_EVAL.items()
                                             if f"eval/{key}" in row}
        if not evals:
            raise ValueError(f"{run_dir}/metrics.jsonl has no evaluation")
        run = {f"step_{k}": {"step_count": step} | evals[step] for k, step in enumerate(sorted(evals))}
        final = evals[max(evals)]
        if os.path.exists(os.path.join(run_dir, "eval_only.jsonl")):
            with open(os.path.join(run_dir, "eval_only.jsonl")) as f:
                last = json.loads(f.read().strip().splitlines()[-1])
            final = {name: [last[f"eval/{key}"]] for name, key in MARL_EVAL.items() if f"eval/{key}" in last}
        run["absolute_metrics"] = final
        env = ("MaMuJoCo" if args["scenario"] != "Targets" else "Targets") if "scenario" in args else \
            {"smax": "SMAX", "sc2": "SMAC", "targets": "Targets"}[args["backend"]]
        algorithms = data.setdefault(env, {}).setdefault(task_id(args).replace("/", "_"), {})
        runs = algorithms.setdefault(run_label(args, p.group_by or ["method"]), {})
        if f"seed_{args['seed']}" in runs:
            raise ValueError(f"{run_dir}: a second run of seed {args['seed']} in its group (--group-by tells them "
                             "apart)")
        runs[f"seed_{args['seed']}"] = run
    return data


def main(p: Plot) -> None:
    if p.eval_only and (p.window or p.metric in STATE_ERROR):
        raise ValueError("--eval-only scores a run by one evaluation: it takes neither --window nor a state error")
    if p.per_agent and p.metric in STATE_ERROR:
        raise ValueError("--per-agent draws per-agent metrics; the state error is the system's")
    if p.marl_eval:
        data = export_marl_eval(p)
        with open(p.marl_eval, "w") as f:
            json.dump(data, f, indent=1)
        print(f"wrote {p.marl_eval}: {sum(len(r) for e in data.values() for t in e.values() for r in t.values())} runs")
        return
    metrics = agent_metrics(p) if p.per_agent else [p.metric]
    loaded = [load_groups(p, metric) for metric in metrics]
    points = published_points(p.published, task_id(loaded[0][2]), p.metric) if p.published else []

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(4, len(metrics))  # panels per row
    rows = math.ceil(len(metrics) / cols)
    width = 6 + 3.5 * (cols - 1) + 2.5 * bool(points)  # room for the legend beside the axes (draw_published)
    fig, axes = plt.subplots(rows, cols, figsize=(width, 4 * rows), sharey=p.per_agent, squeeze=False)
    for ax in axes.flat[len(metrics):]:
        ax.set_visible(False)
    xlabel = "imagination horizon" if p.metric in STATE_ERROR else "env steps"
    ylabel = {"state_error": "global-state MSE", "state_error_nmse": "global-state MSE / state variance"}.get(
        p.metric, p.metric)
    lazy, per_agent = lazy_agents(loaded[0][2]), []
    for i, (ax, metric, (groups, evaluated, _)) in enumerate(zip(axes.flat, metrics, loaded)):
        per_agent.append(draw(ax, p, metric, groups, evaluated, xlabel))
        for line in robust_statistics(per_agent[-1], p.bootstrap_reps):
            print(line)
        title = (f"agent {i}" + (" (lazy: no effect)" if i in lazy else "")) if p.per_agent else p.title or metric
        ax.set(xlabel=xlabel, ylabel=ylabel if i % cols == 0 else None, title=title)
    if not draw_published(axes[0][0], points, max(s[-1] for g in loaded[0][0].values() for s, _ in g)):
        axes[0][0].legend()
    if p.per_agent and lazy:  # the known answer: a lazy agent's credit is 0; docs/known_answer.md states this ratio
        for label in per_agent[0]:
            ratio = (np.mean([per_agent[i][label] for i in lazy], 0)
                     / np.mean([per_agent[i][label] for i in range(len(metrics)) if i not in lazy], 0))
            (m,), (c,) = mean_and_ci(ratio[:, None])
            print(f"{label}: lazy / working agents' {p.metric}<i>, per run: {' '.join(f'{r:.2f}' for r in ratio)}; "
                  f"mean {m:.3g}" + (f" +- {c:.3g}" if len(ratio) > 1 else ""))
    if p.per_agent:
        fig.suptitle(p.title or f"{p.metric}<i>")
    fig.tight_layout()
    fig.savefig(p.out, dpi=120)
    print(f"wrote {p.out}")


if __name__ == "__main__":
    try:
        main(tyro.cli(Plot))
    except ValueError as e:
        sys.exit(f"error: {e}")
