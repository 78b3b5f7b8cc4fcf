"""The RL benchmark: does a marked label save labels in RL?

    python recipes/rl_benchmark.py --protocol rl_benchmark_spread   # the grid on this machine, two runs at a time
    python recipes/rl_benchmark.py --seeds 1 --tasks walker-walk --conditions pebble contribution -- eval.every=1000
    python recipes/rl_benchmark.py --protocol rl_benchmark_spread --collect runs/rl_benchmark_spread  # rows from runs
    python recipes/rl_benchmark.py --protocol rl_benchmark_spread --report   # tables and figures from the CSVs

Two protocols, each a sweep of ``recipes/sweeps/`` with its own CSVs, so their rows never mix:
``rl_benchmark`` (the first grid: all 100 labels in rounds of 20 by step 8000; PEBBLE, the ``contribution``
loss with 100 and 50 labels, its random-marks control, the same loss with the reward SAC sees standardised,
the paper's loss) and ``rl_benchmark_spread`` (every budget in 10 rounds 5000 steps apart, from step 2000 to
47000; PEBBLE at 100 and 200 labels, ``contribution`` at 100 and 50, its random-marks control, and true-reward
SAC as the ceiling). The tasks, seeds and conditions are the sweep's; the conditions are
``recipes/rl_condition/*.yaml``. Each run is ``python recipes/sac_annopref.py +sweeps=P +rl_condition=C
env.name=T seed=S resume=auto``, in ``runs/P/T/C/seedS``, with this checkout's library; a run that was stopped
continues from its checkpoint. The cells go seed-major (every task and condition of seed 0, then seed 1, ...),
so a grid stopped part-way is balanced. As each run ends, one row is appended to ``--csv``
(``docs/results/P.csv``): task, condition, labels, seed, ``final_score`` (the mean ``eval/score``, true return /
1000, of the last ``--last-k`` evaluations), ``auc`` (the mean over all evaluations), the learned reward's
quality on the agent's own data at the evaluations (``pearson``, ``spearman``, ``accuracy``, each as
``_final``, the mean of the last ``--last-k``, and ``_mean``, over all; empty for ``sac``), the steps, the run's
wall minutes and its directory; its evaluations go to ``P_evals.csv`` beside it, so the curves need no run
directories. Cells already in the CSV are not run again, so an unfinished grid continues where it stopped.

``--report`` writes ``P.md`` beside the CSV: final score and AUC per condition and task with 95% bootstrap
intervals over seeds (stratified by task when pooled), each condition as a share of true-reward SAC, the
reward-quality measures, every comparison paired by seed with its bootstrap and t intervals, the paired SD,
the smallest difference the seeds detect with 80% power and the paired win rate, the unpaired P(improvement)
in its own table, label efficiency (final score) and the label exchange rate (reward quality), the spread
between seeds on each ruler, the grid's run time, and ``P_curves.png`` (``recipes/analyze.py``'s curves of the
evaluations CSV).
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from recipes.analyze import AnalysisError, Grid, Run, counted, curve, load_run, plot_curves
from torchrl_annopref._utils import check_int
from torchrl_annopref.evaluation import (
    bootstrap_ci,
    exchange_rate,
    minimal_detectable_difference,
    paired_t_interval,
    paired_win_rate,
    pooled_sd,
    probability_of_improvement,
    stratified_bootstrap_indices,
)

RECIPES = Path(__file__).resolve().parent
ROOT = RECIPES.parent
#: The protocols, each a sweep of ``sweeps/`` with its own CSVs (``docs/results/<protocol>.csv``) and run
#: directories: ``rl_benchmark``, all labels by step 8000 (the first grid), and ``rl_benchmark_spread``, the
#: labels in 10 rounds spread over the run, with the reward's quality logged and true-reward SAC as a ceiling.
PROTOCOLS = ("rl_benchmark", "rl_benchmark_spread")
CONDITIONS = sorted(p.stem for p in (RECIPES / "rl_condition").glob("*.yaml"))
#: The reward-quality measures (``reward_quality/*`` of sac_annopref.py), each in a row as its ``_final`` (mean of
#: the last ``last_k`` evaluations, as ``final_score``) and its ``_mean`` (over all evaluations, as ``auc``).
QUALITY = ("pearson", "spearman", "accuracy")
QUALITY_FIELDS = [f"{q}_{kind}" for q in QUALITY for kind in ("final", "mean")]
FIELDS = ["task", "condition", "labels", "seed", "final_score", "auc", *QUALITY_FIELDS, "steps", "minutes", "run_dir"]
#: The curves CSV's columns from ``analyze.EVAL_EXTRAS``: the learned reward's eval return, SAC's alpha and the
#: reward's quality.
EXTRA_FIELDS = {
    "learned_return": "eval/learned_return",
    "alpha": "alpha",
    **{q: f"reward_quality/{q}" for q in QUALITY},
}
EVAL_FIELDS = ["task", "condition", "seed", "step", "labels", "score", *EXTRA_FIELDS]
FRAME_SKIP = 4  # the sweep's preset (quick) action repeat: the curves' x axis is agent steps
#: (condition, baseline) pairs the report compares, paired by seed.
COMPARISONS = [
    ("contribution", "pebble"),
    ("contribution", "contribution_random"),
    ("contribution_standardized", "contribution"),
    ("contribution_50labels", "pebble"),
    ("paper", "pebble"),
    ("pebble_200labels", "pebble"),
    ("contribution", "pebble_200labels"),
]
#: Label efficiency: the contribution loss at each of its budgets against PEBBLE's 100 labels.
EFFICIENCY_BASELINE, EFFICIENCY_CONDITIONS = "pebble", ("contribution_50labels", "contribution")
JUDGED_FROM = 3  # seeds: fewer give a bootstrap interval that is only the differences themselves


def sweep_grid(protocol: str = "rl_benchmark") -> tuple[list[str], list[str], list[int]]:
    """The tasks, conditions and seeds of ``sweeps/<protocol>.yaml`` (a sweep's own or those of the sweep it
    builds on, its first default)."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    sweep = OmegaConf.load(RECIPES / "sweeps" / f"{protocol}.yaml")
    base = [d for d in sweep.get("defaults", []) if isinstance(d, str) and d in PROTOCOLS]
    params = OmegaConf.merge(
        *(OmegaConf.load(RECIPES / "sweeps" / f"{b}.yaml") for b in base), sweep
    ).hydra.sweeper.params
    tasks, conditions = str(params["env.name"]).split(","), str(params["+rl_condition"]).split(",")
    seeds = str(params["seed"])
    if not (seeds.startswith("range(") and seeds.endswith(")")):
        raise ValueError(f"sweeps/{protocol}.yaml: seed must be range(N), got {seeds!r}")
    return tasks, conditions, list(range(int(seeds[len("range(") : -1])))


def run_dir(runs: Path, task: str, condition: str, seed: int) -> Path:
    """Where a cell runs: the sweep's layout under ``runs``."""
    return runs / task / condition / f"seed{seed}"


def row_of(run: Run, condition: str, last_k: int, minutes: float | None = None) -> dict:
    """The CSV row of a finished run (:func:`analyze.load_run`); raises :class:`AnalysisError` if it is not finished."""
    directory = run.path
    if not run.finished or len(run.scores) == 0:
        raise AnalysisError(f"{directory}: not finished (step {run.last_step} of {run.total_frames})")
    quality = {}
    for q in QUALITY:
        values = run.extras.get(f"reward_quality/{q}", np.full(len(run.scores), np.nan))
        for kind, v in (("final", values[-last_k:]), ("mean", values)):
            quality[f"{q}_{kind}"] = round(float(np.nanmean(v)), 6) if np.isfinite(v).any() else ""
    return {
        "task": run.task,
        "condition": condition,
        "labels": int(run.config["feedback.max"]) if run.method != "sac" else 0,
        "seed": run.seed,
        "final_score": round(run.final_score(last_k), 6),
        "auc": round(run.final_score(None), 6),
        **quality,
        "steps": run.last_step,
        "minutes": "" if minutes is None else round(minutes, 1),
        "run_dir": str(directory.relative_to(ROOT) if directory.is_relative_to(ROOT) else directory),
    }


def read_rows(path: Path) -> list[dict]:
    """The results CSV, one row per (task, condition, seed): a cell recorded twice keeps its last row. The
    reward-quality columns are NaN where a row has none (a ``sac`` run, or a CSV from before them)."""
    if not path.exists():
        return []
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    cells = {}
    for row in rows:
        row["seed"], row["labels"] = int(row["seed"]), int(row["labels"])
        row["final_score"], row["auc"] = float(row["final_score"]), float(row["auc"])
        for field in QUALITY_FIELDS:
            row[field] = float(row.get(field) or "nan")
        cells[(row["task"], row["condition"], row["seed"])] = row
    return list(cells.values())


def append_rows(path: Path, rows: list[dict], fields: list[str]) -> None:
    """Rows, flushed: a grid stopped at any moment keeps every finished run's rows. A file written with
    other columns is refused, not appended to (its rows would be misread)."""
    new = not path.exists()
    if not new:
        with path.open(newline="") as f:
            header = next(csv.reader(f), [])
        if header != fields:
            raise ValueError(
                f"{path}: its columns are {','.join(header)}, this version writes {','.join(fields)}; "
                "move it aside and run --collect on the run directories to rewrite it"
            )
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fields)
        if new:
            writer.writeheader()
        writer.writerows(rows)


def curves_path(results: Path) -> Path:
    """The report's figure beside the results CSV: ``rl_benchmark.csv`` -> ``rl_benchmark_curves.png``."""
    return results.with_name(f"{results.stem}_curves.png")


def evals_path(results: Path) -> Path:
    """The learning curves beside the results CSV: ``rl_benchmark.csv`` -> ``rl_benchmark_evals.csv``."""
    return results.with_name(f"{results.stem}_evals.csv")


def eval_rows(run: Run, condition: str) -> list[dict]:
    """A run's evaluations as rows of the curves CSV: step, labels given by then, true score, the extras."""
    extras = {field: run.extras.get(column, np.full(len(run.steps), np.nan)) for field, column in EXTRA_FIELDS.items()}
    return [
        {
            "task": run.task,
            "condition": condition,
            "seed": run.seed,
            "step": int(step),
            "labels": int(labels),
            "score": round(float(score), 6),
            **{f: "" if np.isnan(v[i]) else round(float(v[i]), 6) for f, v in extras.items()},
        }
        for i, (step, score, labels) in enumerate(zip(run.steps, run.scores, run.labels))
    ]


def record_run(results: Path, run: Run, condition: str, last_k: int, minutes: float | None = None) -> dict:
    """Appends a finished run's row to ``results`` and its evaluations to :func:`evals_path`; returns the row."""
    row = row_of(run, condition, last_k, minutes)
    append_rows(evals_path(results), eval_rows(run, condition), EVAL_FIELDS)
    append_rows(results, [row], FIELDS)
    return row


def read_evals(results: Path) -> list[Run]:
    """The curves CSV beside ``results`` as :class:`analyze.Run` objects, one per (task, condition, seed),
    the condition as the method (``[]`` without the file)."""
    path = evals_path(results)
    if not path.exists():
        return []
    cells: dict[tuple, dict[int, dict]] = {}
    with path.open(newline="") as f:
        for row in csv.DictReader(f):  # a run recorded twice (killed between its two appends) counts once
            cells.setdefault((row["task"], row["condition"], int(row["seed"])), {})[int(row["step"])] = row
    runs = []
    for (task, condition, seed), evals in sorted(cells.items()):
        steps = sorted(evals)

        def column(name: str, cast=float, evals=evals, steps=steps) -> np.ndarray:  # bound now, not at call
            return np.array([cast(evals[s].get(name) or "nan") for s in steps])  # NaN where an older CSV lacks it

        runs.append(
            Run(
                path=path,
                task=task,
                teacher="oracle",
                method=condition,
                seed=seed,
                total_frames=steps[-1],
                frame_skip=FRAME_SKIP,
                config={},
                last_step=steps[-1],
                steps=np.array(steps),
                scores=column("score"),
                labels=column("labels", int),
                extras={c: column(f) for f, c in EXTRA_FIELDS.items()},
            )
        )
    return runs


def run_cell(
    runs: Path, protocol: str, task: str, condition: str, seed: int, extra: list[str]
) -> tuple[int, float, Path]:
    """Runs (or continues) one cell of ``protocol`` as its own process; returns (exit code, minutes, log file)."""
    log = runs / "logs" / f"{task}_{condition}_seed{seed}.log"
    command = [
        sys.executable,
        str(RECIPES / "sac_annopref.py"),
        f"+sweeps={protocol}",
        f"+rl_condition={condition}",
        f"env.name={task}",
        f"seed={seed}",
        "resume=auto",
        f"run_dir={run_dir(runs, task, condition, seed)}",
        *extra,
    ]
    # The library of this checkout, not whichever one the interpreter has installed (a grid run from a fixed clone).
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    start = time.time()
    with log.open("w") as f:
        code = subprocess.run(command, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT).returncode
    return code, (time.time() - start) / 60, log


def run_grid(args) -> None:
    """Runs the cells missing from ``args.csv``, seed-major (every condition and task of seed 0, then seed 1, ...),
    so a grid stopped part-way has the same seeds in every cell; each run's rows are appended as it ends."""
    tasks, conditions, seeds = sweep_grid(args.protocol)
    tasks, seeds = args.tasks or tasks, list(range(args.seeds)) if args.seeds else seeds
    conditions = args.conditions or conditions
    done = {(r["task"], r["condition"], r["seed"]) for r in read_rows(args.csv)}
    todo = [(t, c, s) for s in seeds for t in tasks for c in conditions if (t, c, s) not in done]
    print(f"{len(todo)} runs to go ({len(done)} in {args.csv})", flush=True)
    (args.runs / "logs").mkdir(parents=True, exist_ok=True)
    start = time.time()
    with ThreadPoolExecutor(args.workers) as pool:  # each run is its own process, one torch thread
        futures = {pool.submit(run_cell, args.runs, args.protocol, *cell, args.overrides): cell for cell in todo}
        for i, future in enumerate(as_completed(futures), 1):
            task, condition, seed = futures[future]
            code, minutes, log = future.result()
            prefix = f"[{i}/{len(todo)} {(time.time() - start) / 60:5.1f} min] {task} {condition} seed {seed}"
            if code != 0:
                print(f"{prefix}: failed (exit {code}), see {log}", flush=True)
                continue
            row = record_run(
                args.csv, load_run(run_dir(args.runs, task, condition, seed)), condition, args.last_k, minutes
            )
            print(
                f"{prefix}: final score {row['final_score']:.3f}, AUC {row['auc']:.3f} ({minutes:.1f} min)", flush=True
            )


def collect(args) -> None:
    """Rows and curves for the finished runs under ``args.collect`` (a sweep's ``runs/rl_benchmark``) that
    the CSVs lack; a run with a row but no curve (a grid from before the curves CSV) gets its curve."""
    done = {(r["task"], r["condition"], r["seed"]) for r in read_rows(args.csv)}
    curves = {(r.task, r.method, r.seed) for r in read_evals(args.csv)}
    for config in sorted(Path(args.collect).glob("*/*/seed*/config.yaml")):
        directory = config.parent
        condition = directory.parent.name
        try:
            run = load_run(directory)
            row = row_of(run, condition, args.last_k)
        except AnalysisError as err:
            print(f"skipped: {err}")
            continue
        cell = (row["task"], condition, row["seed"])
        if cell not in done:
            record_run(args.csv, run, condition, args.last_k)
            print(f"added {directory}")
        elif cell not in curves:
            append_rows(evals_path(args.csv), eval_rows(run, condition), EVAL_FIELDS)
            print(f"added the curve of {directory}")


# -- report ---------------------------------------------------------------------------------
def _scores(rows, metric, condition, tasks) -> dict[str, dict[int, float]]:
    """Per task, ``{seed: value}`` of the runs of ``condition`` that have the measure (not NaN)."""
    return {
        t: {
            r["seed"]: r[metric]
            for r in rows
            if r["task"] == t and r["condition"] == condition and np.isfinite(r.get(metric, np.nan))
        }
        for t in tasks
    }


def _fmt(ci) -> str:
    if np.isnan(ci[1]):
        return f"{ci[0]:.3f} (1 seed)"
    return f"{ci[0]:.3f} [{ci[1]:.3f}, {ci[2]:.3f}]"


def _pooled(columns: list[list[float]]) -> str:
    """The both-tasks cell: :func:`_mean_ci` over the seed count every task has, named when a task has more
    (so the cell is not read as the per-task cells' mean)."""
    ci = _mean_ci(columns)
    if ci is None:
        return ""
    n = min(len(c) for c in columns)
    return _fmt(ci) + (f" ({n} seeds per task)" if n > 1 and max(len(c) for c in columns) > n else "")


def _mean_ci(columns: list[list[float]]) -> tuple[float, float, float] | None:
    """Mean and stratified-bootstrap 95% interval over ``[seeds, tasks]`` (the same seed count per task);
    with one seed the mean and no interval (NaN bounds), with none ``None``."""
    n = min(len(c) for c in columns)
    if n == 0:
        return None
    if n == 1:
        return float(np.mean([c[0] for c in columns])), float("nan"), float("nan")
    return bootstrap_ci(lambda x: float(x.mean()), np.array([c[:n] for c in columns]).T)


def paired(rows, metric, condition, baseline, tasks) -> list[list[float]]:
    """Per task, the seed-paired differences condition − baseline."""
    a, b = _scores(rows, metric, condition, tasks), _scores(rows, metric, baseline, tasks)
    return [[a[t][s] - b[t][s] for s in sorted(set(a[t]) & set(b[t]))] for t in tasks]


def rescored(rows: list[dict], curves: list[Run], last_k: int) -> list[dict]:
    """``rows`` with final score, AUC and the reward-quality columns computed from each run's curve with
    ``last_k`` (rows without a curve keep theirs, and must have been recorded with the same ``last_k``: the
    default 5)."""
    by_cell = {(r.task, r.method, r.seed): r for r in curves}
    out = []
    for row in rows:
        run = by_cell.get((row["task"], row["condition"], row["seed"]))
        if run is None:
            out.append(row)
            continue
        quality = {}
        for q in QUALITY:
            values = run.extras[f"reward_quality/{q}"]
            for kind, v in (("final", values[-last_k:]), ("mean", values)):
                quality[f"{q}_{kind}"] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
        out.append({**row, "final_score": run.final_score(last_k), "auc": run.final_score(None), **quality})
    return out


#: The rulers of the paired comparisons: the return's two and the reward-quality measures' final values.
RULERS = {
    "final_score": "final score",
    "auc": "AUC",
    "pearson_final": "Pearson (final)",
    "spearman_final": "Spearman (final)",
    "accuracy_final": "held-out accuracy (final)",
}
CEILING = "sac"


def _comparisons(rows: list[dict], conditions):
    """``(condition, baseline, metric, ruler name)`` of each comparison whose two sides the rows hold the metric for."""
    for condition, baseline in COMPARISONS:
        if condition in conditions and baseline in conditions:
            for metric, name in RULERS.items():
                if _has(rows, metric, condition) and _has(rows, metric, baseline):
                    yield condition, baseline, metric, name


def _has(rows: list[dict], metric: str, condition: str) -> bool:
    return any(r["condition"] == condition and np.isfinite(r.get(metric, np.nan)) for r in rows)


def _condition_table(rows, metric: str, conditions: list[str], tasks: list[str]) -> list[str]:
    lines = ["| condition | labels | " + " | ".join(tasks) + " | both tasks |", "|---|---|" + "---|" * (len(tasks) + 1)]
    for c in conditions:
        if not _has(rows, metric, c):
            continue
        per_task = _scores(rows, metric, c, tasks)
        cells = [_fmt(ci) if (ci := _mean_ci([list(per_task[t].values())])) else "" for t in tasks]
        labels = sorted({r["labels"] for r in rows if r["condition"] == c})
        lines.append(
            f"| {c} | {', '.join(map(str, labels))} | "
            + " | ".join(cells)
            + f" | {_pooled([list(per_task[t].values()) for t in tasks])} |"
        )
    return lines + [""]


def write_report(rows: list[dict], out: Path, last_k: int, protocol: str = "rl_benchmark") -> str:
    """``<out's stem>.md`` beside ``out`` (the results CSV of ``protocol``) from its ``rows`` and curves; returns
    its text."""
    check_int("last_k", last_k)
    curves = read_evals(out)
    rows = rescored(rows, curves, last_k)
    tasks = sorted({r["task"] for r in rows})
    conditions = [c for c in CONDITIONS if any(r["condition"] == c for r in rows)]
    quality = any(_has(rows, f"{q}_final", c) for q in QUALITY for c in conditions)
    lines = [
        f"# RL benchmark ({protocol})",
        "",
        f"Made by `python recipes/rl_benchmark.py --protocol {protocol}` (rows: `{out.name}`), reported by "
        f"`python recipes/rl_benchmark.py --protocol {protocol} --report`; {len(rows)} finished runs. final "
        f"score: mean true `eval/score` of the last {last_k} evaluations; AUC: mean over all evaluations. "
        "Intervals: 95% percentile bootstrap over seeds, stratified by task where tasks are pooled.",
        "",
    ]
    for metric, title in (("final_score", "Final score"), ("auc", "AUC")):
        lines += [f"## {title}", ""] + _condition_table(rows, metric, conditions, tasks)
    lines += ceiling_share(rows, conditions, tasks)
    if quality:
        lines += [
            "## The learned reward's quality on the agent's own data",
            "",
            f"Means over the last {last_k} evaluations (`_final` in the CSV; `_mean`, over all of them, is beside "
            "it): per-step Pearson and Spearman correlation of the learned reward with the true one over the "
            "replay buffer's last `eval.reward_quality.transitions` transitions, and preference accuracy on "
            "`eval.reward_quality.pairs` segment pairs of the query pool that share no step with a labelled "
            "query.",
            "",
        ]
        for q in QUALITY:
            lines += [f"### {RULERS[f'{q}_final']}", ""] + _condition_table(rows, f"{q}_final", conditions, tasks)
    lines += paired_comparisons(rows, conditions, tasks) + improvement_probabilities(rows, conditions, tasks)
    lines += (
        label_efficiency(rows, tasks) + exchange_rates(rows, conditions, tasks) + seed_spread(rows, conditions, tasks)
    )
    lines += reward_seen(curves, last_k) + spread(rows, curves, last_k) + run_time(rows, protocol)
    if curves:
        lines += [
            "## Curves",
            "",
            f"![mean eval score over seeds against agent steps]({curves_path(out).name})",
            "",
            f"From `{evals_path(out).name}` (every evaluation of every finished run); band: 95% bootstrap "
            "interval over seeds.",
            "",
        ]
    text = "\n".join(lines)
    out.with_suffix(".md").write_text(text)
    return text


def paired_comparisons(rows, conditions, tasks) -> list[str]:
    """The report's table of seed-paired differences: per comparison, ruler and task (and both tasks), the
    mean difference with its percentile-bootstrap and its t interval, the paired SD, the smallest true
    difference the seeds detect with 80% power at that SD (a two-sided paired t-test at 5%,
    :func:`~torchrl_annopref.evaluation.minimal_detectable_difference`) and the paired win rate."""
    lines = [
        "## Paired differences (by seed)",
        "",
        "condition − baseline, paired by seed (the same env seeds). *bootstrap*: 95% percentile bootstrap of the "
        "mean difference over seeds (stratified by task for both tasks); *t*: the paired t-interval (both tasks: "
        "tasks as strata, the within-task SD pooled); *SD*: the SD of the paired differences (pooled within "
        "tasks); *detectable*: the smallest true difference a two-sided paired t-test at 5% detects with 80% "
        "power at that SD and seed count; *wins*: the share of seeds where the condition is ahead of its own "
        "pair (ties half), the paired counterpart of P(improvement).",
        "",
        "| comparison | ruler | tasks | seeds | mean | bootstrap | t | SD | detectable | wins |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for condition, baseline, metric, name in _comparisons(rows, conditions):
        columns = paired(rows, metric, condition, baseline, tasks)
        for scope, cols in [*((t, [c]) for t, c in zip(tasks, columns)), ("both", columns)]:
            n = min(len(c) for c in cols)
            if n == 0 or (scope == "both" and len(tasks) < 2):
                continue
            d = np.array([c[:n] for c in cols]).T  # [seeds, tasks]
            if n == 1:  # a value, nothing to resolve it with
                lines.append(
                    f"| {condition} − {baseline} | {name} | {scope} | 1 | {d.mean():+.3f} | | | | | "
                    f"{paired_win_rate(d):.2f} |"
                )
                continue
            _, blow, bhigh = bootstrap_ci(lambda x: float(x.mean()), d)
            est, tlow, thigh = paired_t_interval(d)
            sd = pooled_sd(d)
            mdd = minimal_detectable_difference(sd, n, d.shape[1]) if sd > 0 else 0.0
            bold = "**" if blow > 0 or bhigh < 0 else ""
            lines.append(
                f"| {condition} − {baseline} | {name} | {scope} | {n} | {bold}{est:+.3f}{bold} | "
                f"[{blow:+.3f}, {bhigh:+.3f}] | [{tlow:+.3f}, {thigh:+.3f}] | {sd:.3f} | {mdd:.3f} | "
                f"{paired_win_rate(d):.2f} |"
            )
    return lines + ["", "Bold: the bootstrap interval excludes 0.", ""]


def improvement_probabilities(rows, conditions, tasks) -> list[str]:
    """The report's table of the unpaired probability of improvement (rliable's): P(a run of the condition
    scores above a run of the baseline), every run against every run, per task and averaged over tasks."""
    lines = [
        "## P(improvement), unpaired",
        "",
        "P(X > Y) for X a run of the condition and Y one of the baseline, every run against every run of the same "
        "task (ties half; rliable's probability of improvement, the Mann-Whitney U / (n m)); both tasks: the mean "
        "over tasks. It does not use the pairing by seed (the paired table's *wins* does).",
        "",
        "| comparison | ruler | " + " | ".join(tasks) + " | both tasks |",
        "|---|---|" + "---|" * (len(tasks) + 1),
    ]
    for condition, baseline, metric, name in _comparisons(rows, conditions):
        a, b = _scores(rows, metric, condition, tasks), _scores(rows, metric, baseline, tasks)
        cells = [
            probability_of_improvement(list(a[t].values()), list(b[t].values())) if a[t] and b[t] else None
            for t in tasks
        ]
        both = "" if None in cells else f"{np.mean(cells):.2f}"
        lines.append(
            f"| {condition} − {baseline} | {name} | "
            + " | ".join("" if c is None else f"{c:.2f}" for c in cells)
            + f" | {both} |"
        )
    return lines + [""]


def ceiling_share(rows, conditions, tasks) -> list[str]:
    """The report's table of each condition's final score as a share of true-reward SAC's (:data:`CEILING`):
    the ratio of the means over seeds, with a 95% bootstrap interval resampling seeds jointly (paired: the
    runs of one seed share their env seeds); both tasks: the mean of the per-task shares."""
    if CEILING not in conditions:
        return []
    lines = [
        f"## Share of true-reward SAC (`{CEILING}`)",
        "",
        f"Final score over `{CEILING}`'s at the same budget, sizes and seeds: the ratio of the means over the "
        "seeds both have, 95% paired bootstrap interval; both tasks: the mean of the two tasks' shares.",
        "",
        "| condition | " + " | ".join(tasks) + " | both tasks |",
        "|---|" + "---|" * (len(tasks) + 1),
    ]
    ceiling = _scores(rows, "final_score", CEILING, tasks)
    for c in conditions:
        if c == CEILING:
            continue
        score = _scores(rows, "final_score", c, tasks)
        seeds = [sorted(set(score[t]) & set(ceiling[t])) for t in tasks]
        columns = [
            (np.array([score[t][s] for s in ss]), np.array([ceiling[t][s] for s in ss])) for t, ss in zip(tasks, seeds)
        ]
        cells = [_ratio_ci([col]) for col in columns]
        n = min(len(ss) for ss in seeds)
        both = _ratio_ci([(x[:n], y[:n]) for x, y in columns]) if n and len(tasks) > 1 else ""
        lines.append(f"| {c} | " + " | ".join(cells) + f" | {both} |")
    return lines + [""]


def _ratio_ci(columns: list[tuple[np.ndarray, np.ndarray]]) -> str:
    """The mean over tasks of mean(x) / mean(y), with a paired stratified bootstrap interval over seeds."""
    n = min(len(x) for x, _ in columns)
    if n == 0:
        return ""
    x, y = np.array([c[0][:n] for c in columns]).T, np.array([c[1][:n] for c in columns]).T

    def share(a, b):
        return float((a.mean(0) / b.mean(0)).mean())

    if n == 1:
        return _fmt((share(x, y), float("nan"), float("nan")))
    return _fmt(bootstrap_ci(share, x, y, paired=True))


#: The label exchange rate's conditions: the marked budgets and the plain ones they are read against.
EXCHANGE_MARKED = {"contribution_50labels": 50, "contribution": 100}
EXCHANGE_PLAIN = {"pebble": 100, "pebble_200labels": 200}


def exchange_rates(rows, conditions, tasks) -> list[str]:
    """The report's label exchange rate on each reward-quality ruler: how many PEBBLE labels one marked label
    is worth (:func:`~torchrl_annopref.evaluation.exchange_rate`, PEBBLE's quality interpolated in log2(labels)
    between its 100 and 200 labels), with a 95% paired bootstrap interval over seeds (every condition of a seed
    drawn together)."""
    if not all(c in conditions for c in [*EXCHANGE_MARKED, *EXCHANGE_PLAIN]):
        return []
    (low_c, low_n), (high_c, high_n) = sorted(EXCHANGE_PLAIN.items(), key=lambda kv: kv[1])
    lines = [
        "## Label exchange rate on the reward's quality",
        "",
        f"How many PEBBLE labels one marked label is worth: the number of PEBBLE labels whose quality (interpolated "
        f"linearly in log2(labels) between `{low_c}`'s {low_n} and `{high_c}`'s {high_n}, extrapolated beyond them) "
        "equals the marked condition's mean, over its labels. 2 means a marked label does the work of two plain "
        "ones. 95% paired bootstrap interval over seeds (stratified by task for both tasks); *n/a*: PEBBLE's "
        f"quality does not rise from {low_n} to {high_n} labels, so no rate can be read (the interval's share of "
        "such replicates is named).",
        "",
        "| ruler | condition | labels | " + " | ".join(tasks) + " | both tasks |",
        "|---|---|---|" + "---|" * (len(tasks) + 1),
    ]
    for q in QUALITY:
        metric = f"{q}_final"
        if not all(_has(rows, metric, c) for c in [*EXCHANGE_MARKED, *EXCHANGE_PLAIN]):
            continue
        for marked, labels in EXCHANGE_MARKED.items():
            cells = []
            for scope in [*([t] for t in tasks), tasks if len(tasks) > 1 else None]:
                if scope is None:
                    continue
                arrays = _seed_matched(rows, metric, [marked, low_c, high_c], scope)
                cells.append(_rate_cell(arrays, labels, low_n, high_n))
            lines.append(f"| {RULERS[metric]} | {marked} | {labels} | " + " | ".join(cells) + " |")
    return lines + [""]


def _seed_matched(rows, metric, conditions, tasks) -> list[np.ndarray] | None:
    """Per condition, the measure ``[seeds, tasks]`` over the seeds every condition has on every task (the
    same count per task); ``None`` with none."""
    per = [_scores(rows, metric, c, tasks) for c in conditions]
    seeds = [sorted(set.intersection(*(set(p[t]) for p in per))) for t in tasks]
    n = min(len(s) for s in seeds)
    if n == 0:
        return None
    return [np.array([[p[t][ss[i]] for t, ss in zip(tasks, seeds)] for i in range(n)]) for p in per]


def _rate_cell(arrays, labels: int, low_n: int, high_n: int) -> str:
    if arrays is None:
        return ""
    kw = {"marked_labels": labels, "low_labels": low_n, "high_labels": high_n}
    estimate = exchange_rate(*arrays, **kw)
    text = "n/a" if np.isnan(estimate) else f"{estimate:.2f}"
    if len(arrays[0]) < 2:
        return f"{text} (1 seed)"
    rng = np.random.default_rng(0)
    draws = stratified_bootstrap_indices(*arrays[0].shape, 2000, rng)
    t = np.arange(arrays[0].shape[1])[None, :]
    values = np.array([exchange_rate(*(a[d, t] for a in arrays), **kw) for d in draws])
    undefined = np.isnan(values).mean()
    if undefined > 0.025:  # the interval would include replicates with no rate
        return f"{text} [interval undefined: no rise in {100 * undefined:.0f}% of replicates]"
    low, high = np.nanquantile(values, [0.025, 0.975])
    return f"{text} [{low:.2f}, {high:.2f}]"


def seed_spread(rows, conditions, tasks) -> list[str]:
    """The report's table of the spread between seeds on each ruler: per task and condition, the SD over seeds
    of the final score and of each reward-quality measure, and each SD over the spread of that ruler's
    condition means (their max − min over the conditions of the task): how much one seed moves against the
    differences the rulers are asked to resolve."""
    metrics = ["final_score", *(f"{q}_final" for q in QUALITY)]
    if not any(_has(rows, f"{q}_final", c) for q in QUALITY for c in conditions):
        return []
    lines = [
        "## Spread between seeds: the return and the reward's quality",
        "",
        "Per task and condition, the SD over seeds of each ruler; *range*: per task, the max − min of the "
        "conditions' means on that ruler (`sac` left out), the differences the ruler has to tell apart; "
        "*SD / range*: the mean SD over the range (smaller: a ruler that resolves more with the same seeds).",
        "",
        "| task | condition | seeds | " + " | ".join(RULERS[m] for m in metrics) + " |",
        "|---|---|---|" + "---|" * len(metrics),
    ]
    summary = []
    for t in tasks:
        sds = {m: [] for m in metrics}
        means = {m: [] for m in metrics}
        for c in conditions:
            values = {m: [v for v in _scores(rows, m, c, [t])[t].values() if np.isfinite(v)] for m in metrics}
            if len(values["final_score"]) < 2:
                continue
            cells = []
            for m in metrics:
                if len(values[m]) >= 2:
                    sd = float(np.std(values[m], ddof=1))
                    if c != CEILING:
                        sds[m].append(sd)
                        means[m].append(float(np.mean(values[m])))
                    cells.append(f"{sd:.3f}")
                else:
                    cells.append("")
            lines.append(f"| {t} | {c} | {len(values['final_score'])} | " + " | ".join(cells) + " |")
        ratios = []
        for m in metrics:
            spread_ = max(means[m]) - min(means[m]) if len(means[m]) > 1 else 0.0
            ratios.append(f"{np.mean(sds[m]) / spread_:.2f} (range {spread_:.3f})" if spread_ > 0 else "")
        summary.append(f"| {t} | SD / range | | " + " | ".join(ratios) + " |")
    return lines + summary + [""]


def label_efficiency(rows: list[dict], tasks: list[str]) -> list[str]:
    """The report's section: each contribution budget's final score paired with PEBBLE's at 100 labels, and
    the smallest budget that *matches* it: the upper end of the paired 95% interval is at or above 0 (a
    shortfall is not shown), judged from :data:`JUDGED_FROM` seeds on."""
    have = {r["condition"] for r in rows}
    budgets = sorted({(r["labels"], r["condition"]) for r in rows if r["condition"] in EFFICIENCY_CONDITIONS})
    if EFFICIENCY_BASELINE not in have or not budgets:
        return []
    lines = [
        "## Label efficiency",
        "",
        f"Final score of the contribution loss at each budget minus {EFFICIENCY_BASELINE}'s at 100 labels, paired "
        "by seed. A budget *matches* when the upper end of the 95% interval is at or above 0 (a shortfall is not "
        f"shown), and is *below* otherwise; it is judged from {JUDGED_FROM} seeds on (with two, the bootstrap "
        "interval is just the two differences).",
        "",
        "| labels | condition | " + " | ".join(tasks) + " | both tasks |",
        "|---|---|" + "---|" * (len(tasks) + 1),
    ]
    verdicts: dict[str, dict[int, str | None]] = {t: {} for t in [*tasks, "both tasks"]}
    for labels, condition in budgets:
        diffs = paired(rows, "final_score", condition, EFFICIENCY_BASELINE, tasks)
        cells = []
        for name, columns in [*((t, [d]) for t, d in zip(tasks, diffs)), ("both tasks", diffs)]:
            ci = _mean_ci(columns)
            judged = ci is not None and min(len(c) for c in columns) >= JUDGED_FROM
            verdicts[name][labels] = ("matches" if ci[2] >= 0 else "below") if judged else None
            cells.append("" if ci is None else _fmt(ci) + (f" {verdicts[name][labels]}" if judged else ""))
        lines.append(f"| {labels} | {condition} | " + " | ".join(cells) + " |")
    found = ", ".join(f"{name}: {_smallest_match(v)}" for name, v in verdicts.items())
    return lines + ["", f"Smallest budget that matches {EFFICIENCY_BASELINE}'s 100 labels: {found}.", ""]


def _smallest_match(verdicts: dict[int, str | None]) -> str:
    """``{budget: "matches" | "below" | None (not judged)}`` in words: the smallest match, and the smaller
    budgets not judged yet."""
    matching = [b for b, v in sorted(verdicts.items()) if v == "matches"]
    limit = matching[0] if matching else max(verdicts) + 1
    open_ = [str(b) for b, v in sorted(verdicts.items()) if v is None and b < limit]
    pending = f" ({'/'.join(open_)} not judged yet)" if open_ else ""
    if matching:
        return f"{matching[0]}{pending}"
    below = [str(b) for b, v in sorted(verdicts.items()) if v == "below"]
    return f"none of {'/'.join(below)}{pending}" if below else "not judged yet"


def reward_seen(curves: list[Run], last_k: int) -> list[str]:
    """The report's section on the reward SAC saw: per task and condition, the means over seeds of the last
    ``last_k`` evaluations' true return, learned return (the ensemble's mean reward summed over the episode,
    before the standardisation of ``reward.standardize``) and SAC's entropy weight alpha; and the first
    evaluation by which every seed had all its labels (the reward model is not trained after its last round)."""
    cells: dict[tuple, list[Run]] = {}
    for r in curves:
        cells.setdefault((r.task, r.method), []).append(r)
    if not any(np.isfinite(r.extras["alpha"]).any() for r in curves):
        return []
    lines = [
        "## The reward SAC saw",
        "",
        f"Means over seeds of the last {last_k} evaluations: true return (1000 × score), the learned reward's "
        "return over the same episodes (the ensemble's mean; `contribution_standardized`'s SAC saw it "
        "standardised over the replay buffer) and SAC's entropy weight alpha (tuned to a target entropy, so "
        "it follows the scale of the reward SAC sees); *all labels by*: the first evaluation step by which every "
        "seed had been given all its labels (the reward model is not trained after its last round).",
        "",
        "| task | condition | seeds | true return | learned return | alpha | all labels by |",
        "|---|---|---|---|---|---|---|",
    ]

    def mean(values: list[np.ndarray]) -> float:  # over seeds, of each run's last last_k evaluations
        return float(np.nanmean([np.nanmean(v[-last_k:]) for v in values]))

    for (task, condition), runs in sorted(cells.items()):
        lines.append(
            f"| {task} | {condition} | {len(runs)} | {1000 * mean([r.scores for r in runs]):.0f} | "
            f"{mean([r.extras['eval/learned_return'] for r in runs]):.1f} | "
            f"{mean([r.extras['alpha'] for r in runs]):.4f} | "
            f"{max(int(r.steps[np.argmax(r.labels >= r.labels.max())]) for r in runs)} |"
        )
    return lines + [""]


def spread(rows: list[dict], curves: list[Run], last_k: int) -> list[str]:
    """The report's section on where the spread comes from: how much a final score moves within a run (the
    std of its last ``last_k`` evaluations over the square root of their number, the mean over runs; it
    holds the evaluation noise and the policy's drift over those steps, so bounds the noise from above)
    against the spread of final scores between seeds (their std per task and condition, the mean over
    cells of two seeds or more)."""
    within = [
        r.scores[-last_k:].std(ddof=1) / np.sqrt(len(r.scores[-last_k:])) for r in curves if len(r.scores[-last_k:]) > 1
    ]
    cells: dict[tuple, list[float]] = {}
    for r in rows:
        cells.setdefault((r["task"], r["condition"]), []).append(r["final_score"])
    between = [np.std(v, ddof=1) for v in cells.values() if len(v) > 1]
    if not within or not between:
        return []
    return [
        "## Spread within a run and between seeds",
        "",
        f"Within a run (std of its last {last_k} evaluations / sqrt(their number), evaluation noise and the "
        f"policy's drift together; mean over {counted(len(within), 'run')}): {np.mean(within):.3f}. Between seeds "
        f"(std of the final scores of one task and condition, mean over {counted(len(between), 'cell')}): "
        f"{np.mean(between):.3f}.",
        "",
    ]


def run_time(rows: list[dict], protocol: str = "rl_benchmark") -> list[str]:
    """The report's line on how long the grid takes: the runs' wall minutes as the grid logged them (a
    resumed run logs its last process only), and the whole sweep's time at their median, two at a time."""
    minutes = [float(r["minutes"]) for r in rows if r.get("minutes") not in (None, "")]
    if not minutes:
        return []
    tasks, conditions, seeds = sweep_grid(protocol)
    cells = len(tasks) * len(conditions) * len(seeds)
    return [
        "## Run time",
        "",
        f"{counted(len(minutes), 'run')} timed: {sum(minutes) / 60:.1f} h of run time in all, median "
        f"{np.median(minutes):.1f} min a run ({min(minutes):.1f}-{max(minutes):.1f}; a resumed run counts its last "
        f"process only). At that median the sweep's {cells} runs take {cells * np.median(minutes) / 120:.1f} h "
        "two at a time (`--workers 2`).",
        "",
    ]


def plot_benchmark_curves(results: Path, reps: int = 2000) -> Path | None:
    """``rl_benchmark_curves.png`` beside ``results``: per task, each condition's mean eval score over seeds
    against agent steps with its 95% bootstrap band (``recipes/analyze.py``'s figure), from the curves CSV;
    ``None`` without one."""
    runs = read_evals(results)
    if not runs:
        return None
    grid = Grid(runs, last_k=None)
    curves = {
        (t, "oracle", m): curve(cell, reps)
        for t in grid.tasks
        for m in grid.methods
        if (cell := grid.cell(t, "oracle", m))
    }
    path = curves_path(results)
    plot_curves(grid, curves, path, x="step")
    return path


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", type=int, default=2, help="runs at a time (one torch thread each). Default 2")
    parser.add_argument("--tasks", nargs="+", help="override the sweep's tasks")
    parser.add_argument("--seeds", type=int, help="override the sweep's seed count")
    parser.add_argument(
        "--protocol",
        choices=PROTOCOLS,
        default="rl_benchmark",
        help="the sweep (sweeps/<protocol>.yaml), and the default --csv and --runs. Default rl_benchmark",
    )
    parser.add_argument("--conditions", nargs="+", choices=CONDITIONS, help="override the sweep's conditions")
    parser.add_argument("--csv", type=Path, help="the results CSV. Default docs/results/<protocol>.csv")
    parser.add_argument("--runs", type=Path, help="where the runs are made. Default runs/<protocol>")
    parser.add_argument(
        "--last-k", type=int, default=5, help="evaluations in the final score. Default 5 (the last 10k steps)"
    )
    parser.add_argument("--collect", type=Path, help="add the finished runs under this directory to the CSV")
    parser.add_argument("--report", action="store_true", help="write rl_benchmark.md beside the CSV")
    parser.add_argument(
        "overrides", nargs="*", help="config overrides for every run, after `--` (e.g. -- collector.total_frames=2000)"
    )
    args = parser.parse_args(argv)
    args.csv = args.csv or ROOT / "docs" / "results" / f"{args.protocol}.csv"
    args.runs = args.runs or ROOT / "runs" / args.protocol
    if args.collect:
        collect(args)
    elif args.report:
        plot_benchmark_curves(args.csv)
        print(write_report(read_rows(args.csv), args.csv, args.last_k, args.protocol))
    else:
        run_grid(args)


if __name__ == "__main__":
    main()
