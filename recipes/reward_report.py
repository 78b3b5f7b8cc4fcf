"""The reward-learning benchmark's report (``recipes/reward_benchmark.py`` writes it, also from an existing
``results.csv`` with ``--report-only``): ``results.md``, per task and budget each condition's held-out preference
accuracy, per-step reward correlation and learned reward scale with their 95% bootstrap intervals over seeds; the
seed-paired verdicts against PEBBLE, the structural-only control and each loss's random-marks control; the other
teachers' differences to PEBBLE; the ablations; and ``reward_benchmark.png``, both scores against the labels. The
statistics and the cells are :mod:`torchrl_annopref.evaluation`'s."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from torchrl_annopref.evaluation import (
    by_seed,
    format_ci,
    mean_ci,
    paired_by_seed,
    verdict,
)

METRICS = {"accuracy": "held-out preference accuracy", "correlation": "per-step reward correlation"}
#: Tabled but not a score: how large the learned reward is, which sets how much SAC's entropy term weighs.
SCALE = {"reward_scale": "learned reward scale (std of the per-step reward over the held-out steps)"}


def read_rows(path: Path) -> list[dict]:
    """``results.csv``'s rows, numbers as numbers (``reward_scale`` NaN in files from before it)."""
    with path.open() as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        for key in ("seed", "labels"):
            row[key] = int(row[key])
        for key in ("accuracy", "correlation", "reward_scale", "seconds"):
            row[key] = float(row[key]) if row.get(key) not in (None, "") else math.nan  # older files lack reward_scale
    return rows


def write_report(
    rows: list[dict],
    out: Path,
    command: str,
    *,
    conditions: Sequence[str],
    ablations: Sequence[str],
    tasks: Sequence[str],
    teachers: Sequence[str],
    teacher_conditions: Sequence[str],
) -> None:
    """``results.md`` and ``reward_benchmark.png`` in ``out`` from the rows of ``results.csv``, made by ``command``.

    The keywords give the tables' order (those the rows hold are shown): the main ``conditions``, the ``ablations``,
    the ``tasks``, the ``teachers`` (``oracle`` among them) and the ``teacher_conditions`` compared with PEBBLE under
    each teacher but ``oracle``.
    """
    lines = [
        f"# Reward-learning benchmark\n\nMade by `{command}`; {len(rows)} rows of `results.csv`.",
        "Intervals: 95% percentile bootstrap over seeds. Differences are paired by seed "
        "(the same queries, labels and initial weights), averaged over the label budgets unless a budget is named.\n",
    ]
    oracle_rows = [r for r in rows if r["teacher"] == "oracle"]
    main = [c for c in conditions if any(r["condition"] == c for r in oracle_rows)]
    tasks = [t for t in tasks if any(r["task"] == t for r in oracle_rows)] or sorted({r["task"] for r in rows})
    has_scale = any(not math.isnan(r.get("reward_scale", math.nan)) for r in rows)
    measures = {**METRICS, **(SCALE if has_scale else {})}
    lines += condition_tables(oracle_rows, main, tasks, measures) + verdicts(oracle_rows, main, tasks)
    teachers = [t for t in teachers if t != "oracle" and any(r["teacher"] == t for r in rows)]
    if teachers:
        lines += teacher_table(rows, tasks, teachers, teacher_conditions)
    ablations = [c for c in ablations if any(r["condition"] == c for r in rows)]
    if ablations:
        lines += ablation_tables(rows, ablations, measures)
    (out / "results.md").write_text("\n".join(lines))
    plot_labels_curves(oracle_rows, main, tasks, out / "reward_benchmark.png")


def _cell(values: list[float]) -> str:
    """A condition's mean over seeds with its interval (:func:`~torchrl_annopref.evaluation.mean_ci`), or empty."""
    return format_ci(mean_ci([values])) if values else ""


def condition_tables(oracle_rows, main, tasks, measures: dict[str, str]) -> list[str]:
    """Per measure and task, each condition's mean at each budget under the oracle teacher."""
    lines = []
    for metric, title in measures.items():
        budgets = sorted({r["labels"] for r in oracle_rows if r["condition"] in main})
        lines.append(f"## {title} (oracle teacher)\n")
        for task in tasks:
            lines.append(f"**{task}**\n")
            lines.append("| condition | " + " | ".join(f"{b} labels" for b in budgets) + " |")
            lines.append("|---|" + "---|" * len(budgets))
            for c in main:
                cells = [
                    _cell(list(by_seed(oracle_rows, metric, task=task, condition=c, labels=b).values()))
                    for b in budgets
                ]
                lines.append(f"| {c} | " + " | ".join(cells) + " |")
            lines.append("")
    return lines


def verdicts(oracle_rows, main, tasks) -> list[str]:
    """Each condition against PEBBLE, the structural-only control and its own random-marks control, paired by seed
    and averaged over the budgets, with the interval's verdict."""
    lines = [
        "## Verdicts (oracle teacher, mean over budgets, paired by seed)\n",
        "| task | metric | comparison | difference [95% CI] | verdict |",
        "|---|---|---|---|---|",
    ]
    for task in tasks:
        for metric in METRICS:
            for c in main:
                baselines = ["pebble", "structural_only", f"{c}+random"]
                for baseline in baselines[:1] if c == "structural_only" else baselines:
                    d = paired_by_seed(oracle_rows, metric, c, baseline, task=task)
                    if c not in ("pebble", baseline) and not c.endswith("+random") and len(d) >= 2:
                        ci = mean_ci([list(d.values())])
                        lines.append(
                            f"| {task} | {metric} | {c} − {baseline} | {format_ci(ci)} | {verdict(ci[1], ci[2])} |"
                        )
    return lines + [""]


def teacher_table(rows, tasks, teachers, teacher_conditions) -> list[str]:
    """Under each teacher but the oracle, each condition's difference to PEBBLE (mean over tasks and budgets)."""
    lines = [
        "## Teachers: difference to PEBBLE (mean over tasks and budgets, paired by seed)\n",
        "| teacher | condition | accuracy difference | correlation difference |",
        "|---|---|---|---|",
    ]
    for teacher in teachers:
        for c in teacher_conditions[1:]:
            cells = [_teacher_cell(rows, metric, tasks, teacher, c) for metric in METRICS]
            lines.append(f"| {teacher} | {c} | " + " | ".join(cells) + " |")
    return lines + [""]


def _teacher_cell(rows, metric, tasks, teacher, condition) -> str:
    """Mean over tasks of the per-seed paired difference to PEBBLE; tasks are the bootstrap's strata."""
    columns = [list(paired_by_seed(rows, metric, condition, "pebble", task=t, teacher=teacher).values()) for t in tasks]
    if min(len(c) for c in columns) < 2:
        return ""
    return format_ci(mean_ci(columns))


def ablation_tables(rows, ablations, measures: dict[str, str]) -> list[str]:
    """Per measure, the main losses and each ablation at the ablations' budgets, on the ablations' task."""
    task = next(r["task"] for r in rows if r["condition"] in ablations)
    budgets = sorted({r["labels"] for r in rows if r["condition"] in ablations})
    lines = []
    for metric, title in measures.items():
        lines.append(f"## Ablations on {task}: {title}\n")
        lines.append("| condition | " + " | ".join(f"{b} labels" for b in budgets) + " |")
        lines.append("|---|" + "---|" * len(budgets))
        for c in ["pebble", "structural_only", "paper", "standardized", "contribution", *ablations]:
            values = [
                list(by_seed(rows, metric, task=task, teacher="oracle", condition=c, labels=b).values())
                for b in budgets
            ]
            if any(values):
                lines.append(f"| {c} | " + " | ".join(_cell(v) for v in values) + " |")
        lines.append("")
    return lines


def plot_labels_curves(rows, conditions, tasks, path: Path) -> None:
    """Score against labels, one panel per task and metric, one line per condition with its 95% band."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(tasks), figsize=(4.2 * len(tasks), 7), squeeze=False, sharex=True)
    colours = plt.get_cmap("tab10")
    for j, task in enumerate(tasks):
        for i, (metric, title) in enumerate(METRICS.items()):
            ax = axes[i, j]
            for k, c in enumerate(conditions):
                budgets = sorted({r["labels"] for r in rows if r["task"] == task and r["condition"] == c})
                stats = [
                    mean_ci([list(by_seed(rows, metric, task=task, condition=c, labels=b).values())]) for b in budgets
                ]
                if not stats:
                    continue
                mean, low, high = np.array(stats).T
                style = "--" if c.endswith("+random") else "-"
                colour = colours(k // 2 + 1 if c not in ("pebble", "structural_only") else (0 if c == "pebble" else 7))
                ax.plot(budgets, mean, style, color=colour, label=c, marker="o", markersize=3)
                ax.fill_between(budgets, low, high, color=colour, alpha=0.12)
            ax.set_xscale("log")
            ax.set_xticks(sorted({r["labels"] for r in rows if r["task"] == task}))
            ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
            ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
            ax.set_title(f"{task}: {title}", fontsize=9)
            ax.set_xlabel("labels (log scale)")
            ax.grid(alpha=0.3)
    handles, names = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=min(len(names), 8), fontsize=8, frameon=False)
    fig.suptitle(
        "Reward learning from preferences: mean over seeds, 95% bootstrap band "
        "(dashed: the same loss with random marks)",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    fig.savefig(path, dpi=120)
    plt.close(fig)
