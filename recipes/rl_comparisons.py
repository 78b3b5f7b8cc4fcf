"""The RL benchmark report's comparisons between conditions (``recipes/rl_report.py`` writes them): the seed-paired
differences on each ruler with their bootstrap and t intervals, the paired SD, the detectable difference and the
paired win rate; the unpaired P(improvement); label efficiency (each budget of the contribution loss against PEBBLE's
100 labels) and the label exchange rate on the reward's quality."""

from __future__ import annotations

import numpy as np

from recipes.rl_grid import QUALITY, has_measure, seed_values
from torchrl_annopref.evaluation import (
    bootstrap_ci,
    exchange_rate,
    format_ci,
    mean_ci,
    minimal_detectable_difference,
    paired_by_seed,
    paired_t_interval,
    paired_win_rate,
    pooled_sd,
    probability_of_improvement,
    stratified_bootstrap_indices,
)

#: (condition, baseline) pairs the report compares, paired by seed.
COMPARISONS = [
    ("contribution", "pebble"),
    ("contribution", "contribution_random"),
    ("contribution_standardized", "contribution"),
    ("contribution_50labels", "pebble"),
    ("paper", "pebble"),
    ("pebble_200labels", "pebble"),
    ("contribution", "pebble_200labels"),
    ("contribution_fpb10", "contribution"),
]
#: Label efficiency: the contribution loss at each of its budgets against PEBBLE's 100 labels.
EFFICIENCY_BASELINE, EFFICIENCY_CONDITIONS = "pebble", ("contribution_50labels", "contribution")
JUDGED_FROM = 3  # seeds: fewer give a bootstrap interval that is only the differences themselves
#: The rulers of the paired comparisons: the return's two and the reward-quality measures' final values.
RULERS = {
    "final_score": "final score",
    "auc": "AUC",
    "pearson_final": "Pearson (final)",
    "spearman_final": "Spearman (final)",
    "accuracy_final": "held-out accuracy (final)",
}


def paired(rows, metric, condition, baseline, tasks) -> list[list[float]]:
    """Per task, the seed-paired differences condition − baseline."""
    return [list(paired_by_seed(rows, metric, condition, baseline, task=t).values()) for t in tasks]


def _comparisons(rows: list[dict], conditions):
    """``(condition, baseline, metric, ruler name)`` of each comparison whose two sides the rows hold the metric for."""
    for condition, baseline in COMPARISONS:
        if condition in conditions and baseline in conditions:
            for metric, name in RULERS.items():
                if has_measure(rows, metric, condition) and has_measure(rows, metric, baseline):
                    yield condition, baseline, metric, name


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
        a, b = seed_values(rows, metric, condition, tasks), seed_values(rows, metric, baseline, tasks)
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
            ci = mean_ci(columns)
            judged = ci is not None and min(len(c) for c in columns) >= JUDGED_FROM
            verdicts[name][labels] = ("matches" if ci[2] >= 0 else "below") if judged else None
            cells.append("" if ci is None else format_ci(ci) + (f" {verdicts[name][labels]}" if judged else ""))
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
        if not all(has_measure(rows, metric, c) for c in [*EXCHANGE_MARKED, *EXCHANGE_PLAIN]):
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
    per = [seed_values(rows, metric, c, tasks) for c in conditions]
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
