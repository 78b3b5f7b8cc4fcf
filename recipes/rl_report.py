"""The RL benchmark's report, ``docs/results/<protocol>.md`` beside the protocol's CSV (``python recipes/rl_benchmark.py
--protocol P --report``): final score and AUC per condition and task, the share of true-reward SAC, the reward's
quality, the seed-paired comparisons and the unpaired P(improvement), label efficiency and the label exchange rate,
the spread between seeds, the reward SAC saw, the run time and the curves (``recipes/rl_benchmark.py``'s docstring
says what each is). The statistics and the cells are :mod:`torchrl_annopref.evaluation`'s."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recipes.figures import curve, plot_curves
from recipes.rl_comparisons import (
    RULERS,
    exchange_rates,
    improvement_probabilities,
    label_efficiency,
    paired_comparisons,
)
from recipes.rl_grid import (
    CONDITIONS,
    QUALITY,
    curves_path,
    evals_path,
    has_measure,
    read_evals,
    rescored,
    seed_values,
    sweep_grid,
)
from recipes.runs import Grid, Run
from torchrl_annopref._utils import check_int
from torchrl_annopref.evaluation import (
    counted,
    format_ci,
    mean_ci,
    ratio_of_means_ci,
)

CEILING = "sac"


def _pooled(columns: list[list[float]]) -> str:
    """The both-tasks cell: :func:`~torchrl_annopref.evaluation.mean_ci` over the seed count every task has, named when a task has more
    (so the cell is not read as the per-task cells' mean)."""
    ci = mean_ci(columns)
    if ci is None:
        return ""
    n = min(len(c) for c in columns)
    return format_ci(ci) + (f" ({n} seeds per task)" if n > 1 and max(len(c) for c in columns) > n else "")


def _condition_table(rows, metric: str, conditions: list[str], tasks: list[str]) -> list[str]:
    lines = ["| condition | labels | " + " | ".join(tasks) + " | both tasks |", "|---|---|" + "---|" * (len(tasks) + 1)]
    for c in conditions:
        if not has_measure(rows, metric, c):
            continue
        per_task = seed_values(rows, metric, c, tasks)
        cells = [format_ci(ci) if (ci := mean_ci([list(per_task[t].values())])) else "" for t in tasks]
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
    quality = any(has_measure(rows, f"{q}_final", c) for q in QUALITY for c in conditions)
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
    ceiling = seed_values(rows, "final_score", CEILING, tasks)
    for c in conditions:
        if c == CEILING:
            continue
        score = seed_values(rows, "final_score", c, tasks)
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
    """The cell of :func:`~torchrl_annopref.evaluation.ratio_of_means_ci` (empty without a seed)."""
    ci = ratio_of_means_ci(columns)
    return "" if ci is None else format_ci(ci)


def seed_spread(rows, conditions, tasks) -> list[str]:
    """The report's table of the spread between seeds on each ruler: per task and condition, the SD over seeds
    of the final score and of each reward-quality measure, and each SD over the spread of that ruler's
    condition means (their max − min over the conditions of the task): how much one seed moves against the
    differences the rulers are asked to resolve."""
    metrics = ["final_score", *(f"{q}_final" for q in QUALITY)]
    if not any(has_measure(rows, f"{q}_final", c) for q in QUALITY for c in conditions):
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
            values = {m: [v for v in seed_values(rows, m, c, [t])[t].values() if np.isfinite(v)] for m in metrics}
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

    def mean(values: list[np.ndarray], fmt: str) -> str:  # over seeds, of each run's last last_k evaluations
        tails = [v[-last_k:] for v in values if np.isfinite(v[-last_k:]).any()]
        return format(float(np.mean([np.nanmean(v) for v in tails])), fmt) if tails else "—"

    for (task, condition), runs in sorted(cells.items()):
        labelled = all(r.labels.max() > 0 for r in runs)  # `sac` learns no reward: no labels, no learned return
        lines.append(
            f"| {task} | {condition} | {len(runs)} | {mean([1000 * r.scores for r in runs], '.0f')} | "
            f"{mean([r.extras['eval/learned_return'] for r in runs], '.1f')} | "
            f"{mean([r.extras['alpha'] for r in runs], '.4f')} | "
            + (f"{max(int(r.steps[np.argmax(r.labels >= r.labels.max())]) for r in runs)} |" if labelled else "— |")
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
    against agent steps with its 95% bootstrap band (``recipes/figures.py``'s, as ``recipes/analyze.py`` draws it), from the curves CSV;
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
