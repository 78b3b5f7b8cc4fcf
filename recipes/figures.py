"""The figures of a sweep's runs: per task and teacher, each method's mean eval score over seeds against steps or
labels with a 95% bootstrap band (:func:`plot_curves`), and each method's optimality gap with its interval
(:func:`plot_optimality_gap`); ``recipes/analyze.py`` and ``recipes/rl_report.py`` draw them."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from recipes.reward_learning import METHODS
from recipes.runs import Grid, Run
from torchrl_annopref.evaluation import bootstrap_ci, counted, mean


def curve(runs: list[Run], reps: int) -> dict[str, np.ndarray]:
    """Per evaluation step: the runs' mean score with its 95 % bootstrap interval, mean labels, run count.

    Evaluations are matched by step (DMC's fixed-length episodes put every run's at the same steps).
    """
    steps = np.array(sorted({int(s) for r in runs for s in r.steps}))
    out = {k: np.zeros(len(steps)) for k in ("mean", "low", "high", "labels", "n")}
    for i, step in enumerate(steps):
        at = [(r.scores[r.steps == step][-1], r.labels[r.steps == step][-1]) for r in runs if step in r.steps]
        scores, labels = np.array(at).T
        out["mean"][i], out["low"][i], out["high"][i] = bootstrap_ci(mean, scores[:, None], reps=reps)
        out["labels"][i], out["n"][i] = labels.mean(), len(at)
    out["step"] = steps
    return out


def method_styles(methods: list[str]) -> dict[str, dict]:
    """A colour and a line style per method, the same in every figure (overlapping curves stay apart)."""
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    dashes = ["-", "--", ":", "-."]
    order = list(METHODS) + [m for m in methods if m not in METHODS]
    return {
        m: {"color": palette[order.index(m) % len(palette)], "ls": dashes[order.index(m) % len(dashes)]}
        for m in methods
    }


def step_label(grid: Grid) -> str:
    skips = {r.frame_skip for r in grid.runs}
    return "env steps" if skips == {1} else f"agent steps (action repeat {', '.join(map(str, sorted(skips)))})"


def plot_curves(grid: Grid, curves: dict, path: Path, x: str) -> None:
    """Tasks as rows, teachers as columns; per method the mean score and its band against ``x``."""
    nrows, ncols = len(grid.tasks), len(grid.teachers)
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(3.3 * ncols + 0.6, 2.7 * nrows + 0.9), sharey=True, sharex=True, squeeze=False
    )
    styles = method_styles(grid.methods)
    for i, task in enumerate(grid.tasks):
        for j, teacher in enumerate(grid.teachers):
            ax = axes[i, j]
            for method in grid.methods:
                c = curves.get((task, teacher, method))
                if c is None or (x == "labels" and not c["labels"].any()):
                    continue
                xs, end = c["step"], len(c["step"])
                if x == "labels":  # up to the first evaluation after the last label: the rest is one x
                    xs, end = c["labels"], int(np.argmax(c["labels"] >= c["labels"].max())) + 1
                ax.plot(
                    xs[:end],
                    c["mean"][:end],
                    **styles[method],
                    lw=1.8,
                    marker="o" if end <= 30 else None,
                    ms=3.5,
                    label=f"{method} ({counted(int(c['n'].max()), 'seed')})",
                )
                ax.fill_between(
                    xs[:end], c["low"][:end], c["high"][:end], color=styles[method]["color"], alpha=0.2, lw=0
                )
            ax.set_title(f"{task} · {teacher}", fontsize=10)
            ax.grid(alpha=0.3)
            if ax.has_data():
                ax.legend(fontsize=8, loc="best")
            if j == 0:
                ax.set_ylabel("eval score (true return / score_max)")
            if i == nrows - 1:
                ax.set_xlabel(step_label(grid) if x == "step" else "labels given (feedback/labels)")
    what = "against training steps" if x == "step" else "against the labels given (until the last label)"
    # Wrapped: a one-panel figure is narrower than the title.
    fig.suptitle(
        f"Mean evaluation score over seeds {what}\n(band: 95% bootstrap CI over seeds)", fontsize=10 if ncols > 1 else 8
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_optimality_gap(grid: Grid, aggregates: dict, path: Path) -> None:
    """Per teacher (rows) and method: the optimality gap (tick) and its 95 % interval (bar)."""
    colors = {m: style["color"] for m, style in method_styles(grid.methods).items()}
    fig, ax = plt.subplots(figsize=(8, 0.3 * len(grid.teachers) * max(len(grid.methods), 2) + 1.5))
    height, labelled = 0.8 / max(len(grid.methods), 1), set()
    for i, teacher in enumerate(grid.teachers):
        for j, method in enumerate(grid.methods):
            agg = aggregates.get((teacher, method))
            if agg is None:
                continue
            y = i + (j - (len(grid.methods) - 1) / 2) * height
            est, low, high = agg["optimality_gap"]
            ax.barh(
                y,
                high - low,
                left=low,
                height=height * 0.8,
                color=colors[method],
                alpha=0.45,
                label=None if method in labelled else method,
            )
            labelled.add(method)
            ax.vlines(est, y - height * 0.4, y + height * 0.4, color=colors[method], lw=2.5)
    if aggregates:  # bars stick to their left end: pad the limits by hand
        low = min(a["optimality_gap"][1] for a in aggregates.values())
        high = max(a["optimality_gap"][2] for a in aggregates.values())
        pad = 0.05 * (high - low) or 0.01
        ax.set_xlim(low - pad, high + pad)
    ax.set_yticks(range(len(grid.teachers)), grid.teachers)
    ax.invert_yaxis()
    ax.set_ylabel("B-Pref teacher preset")
    ax.set_xlabel("optimality gap of the final score (lower is better)")
    ax.grid(axis="x", alpha=0.3)
    if ax.has_data():
        ax.legend(title="method", fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1))  # beside the bars
    else:
        ax.text(0.5, 0.5, "no finished run with an evaluation", ha="center", va="center", transform=ax.transAxes)
    shape = {(a["tasks"], a["runs"]) for a in aggregates.values()}
    over = "{} task(s) × {} seed(s)".format(*shape.pop()) if len(shape) == 1 else "the tasks"
    ax.set_title(
        f"Optimality gap of the final scores over {over}\n(line: estimate, bar: 95% stratified-bootstrap CI)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
