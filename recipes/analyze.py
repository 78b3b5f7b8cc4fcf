"""The paper's figures and tables from a sweep's runs: ``python recipes/analyze.py RUN_DIR... [--out analysis]``.

Reads every run under the given directories. A run is a directory holding ``metrics.csv`` and
``config.yaml``, as ``recipes/sac_annopref.py`` writes them; it is grouped by task (``env.name``),
teacher (``feedback.teacher``), ``method`` and ``seed`` from its ``config.yaml``, and its evaluations
are the ``metrics.csv`` rows with an ``eval/score`` (the labels at each evaluation are the last
``feedback/labels`` logged up to it). A grid may be partial, runs may still be training or have no
evaluation yet: what is missing is listed, not fatal.

Writes to ``--out`` (default ``analysis/``):

- ``figure1_curves.png``: per task (rows) and teacher (columns), the mean ``eval/score`` over seeds
  against steps for each method, with a 95 % bootstrap band over seeds (the paper's Figure 1 is the
  ``oracle`` column).
- ``figure2_optimality_gap.png``: per teacher, each method's optimality gap of the final scores over
  all tasks with a 95 % stratified-bootstrap interval (the paper's Figure 2).
- ``score_vs_labels.png``: ``eval/score`` against ``feedback/labels``, laid out as Figure 1, up to the
  first evaluation after the last label.
- ``results.md``: mean, median, IQM and optimality gap with intervals per teacher and method, the
  probability of improvement of one method over the other, per-task final scores, the run counts,
  what is missing, and the command that wrote it.

The final score of a run is the mean ``eval/score`` of its last ``--last-k`` evaluations (all of them
if it has fewer; ``--last-k all``: every evaluation, the normalised area under its learning curve).
Only finished runs (last step = ``collector.total_frames``) have one, unless ``--include-unfinished``.
The statistics are :mod:`torchrl_annopref.evaluation`'s (rliable's estimators, stratified bootstrap). The runs are
read by ``recipes/runs.py`` and the figures drawn by ``recipes/figures.py``; this command computes the aggregates and
writes ``results.md``.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np

from recipes.figures import curve, plot_curves, plot_optimality_gap
from recipes.runs import AnalysisError, Grid, find_runs
from torchrl_annopref.evaluation import AGGREGATES, bootstrap_ci, format_ci, mean, probability_of_improvement

AGGREGATE_LABELS = {"mean": "mean", "median": "median", "iqm": "IQM", "optimality_gap": "optimality gap"}


def write_results(
    grid: Grid,
    aggregates: dict,
    improvement: dict,
    per_task: dict,
    problems: list[str],
    compare: tuple[str, str],
    command: str,
    path: Path,
) -> None:
    """``results.md``: the aggregates, P(A > B), per-task final scores, run counts, problems, the command."""
    k = "every evaluation" if grid.last_k is None else f"the last {grid.last_k} evaluations"
    lines = [
        "# Results",
        "",
        f"Final score of a run: the mean `eval/score` of {k} (all if it has fewer); "
        + ("unfinished runs included." if grid.include_unfinished else "finished runs only."),
        "Intervals: 95 % percentile stratified bootstrap (each task's runs resampled independently), "
        "`torchrl_annopref.evaluation`; see docs/statistics.md.",
        "",
    ]
    lines += aggregate_table(aggregates) + improvement_table(improvement, compare) + per_task_table(grid, per_task)
    lines += run_counts(grid)
    lines += [f"- {p}" for p in problems] or ["Nothing: every grid point has a finished run."]
    lines += ["", "## Command", "", "```bash", command, "```", ""]
    path.write_text("\n".join(lines))


def aggregate_table(aggregates: dict) -> list[str]:
    """``results.md``'s aggregates over tasks, per teacher and method, with their intervals."""
    lines = [
        "## Aggregates over tasks",
        "",
        "| teacher | method | tasks | runs per task | " + " | ".join(AGGREGATE_LABELS.values()) + " |",
        "|---|---|---|---|" + "---|" * len(AGGREGATE_LABELS),
    ]
    for (teacher, method), agg in aggregates.items():
        lines.append(
            f"| {teacher} | {method} | {agg['tasks']} | {agg['runs']} | "
            + " | ".join(format_ci(agg[name]) for name in AGGREGATE_LABELS)
            + " |"
        )
    return lines


def improvement_table(improvement: dict, compare: tuple[str, str]) -> list[str]:
    """``results.md``'s probability of improvement P(A > B) per teacher."""
    a, b = compare
    lines = [
        "",
        f"## Probability of improvement P({a} > {b})",
        "",
        f"| teacher | tasks | runs per task ({a} / {b}) | P({a} > {b}) |",
        "|---|---|---|---|",
    ]
    for teacher, (poi, tasks, runs_a, runs_b) in improvement.items():
        lines.append(f"| {teacher} | {tasks} | {runs_a} / {runs_b} | {format_ci(poi)} |")
    if not improvement:
        lines.append(f"| (no teacher with final scores of both {a} and {b}) | | | |")
    return lines


def per_task_table(grid: Grid, per_task: dict) -> list[str]:
    """``results.md``'s mean final score per task, teacher and method, with its interval and run count."""
    lines = [
        "",
        "## Final score per task",
        "",
        "Mean over seeds [95 % bootstrap CI] (runs).",
        "",
        "| task | teacher | " + " | ".join(grid.methods) + " |",
        "|---|---|" + "---|" * len(grid.methods),
    ]
    for task in grid.tasks:
        for teacher in grid.teachers:
            cells = [
                f"{format_ci(per_task[(task, teacher, m)][0])} ({per_task[(task, teacher, m)][1]})"
                if (task, teacher, m) in per_task
                else "–"
                for m in grid.methods
            ]
            lines.append(f"| {task} | {teacher} | " + " | ".join(cells) + " |")
    return lines


def run_counts(grid: Grid) -> list[str]:
    """``results.md``'s runs found per grid point and the grid's size, up to the heading of what is missing."""
    lines = [
        "",
        "## Runs",
        "",
        "Runs found (finished / with a final score / all).",
        "",
        "| task | teacher | " + " | ".join(grid.methods) + " |",
        "|---|---|" + "---|" * len(grid.methods),
    ]
    for task in grid.tasks:
        for teacher in grid.teachers:
            counts = []
            for method in grid.methods:
                cell = grid.cell(task, teacher, method)
                counts.append(
                    f"{sum(r.finished for r in cell)} / {len(grid.final_scores(task, teacher, method))} / {len(cell)}"
                )
            lines.append(f"| {task} | {teacher} | " + " | ".join(counts) + " |")
    return lines + [
        "",
        f"{len(grid.runs)} runs: {len(grid.tasks)} task(s), {len(grid.teachers)} teacher(s), "
        f"{len(grid.methods)} method(s), seeds {', '.join(map(str, grid.seeds))}.",
        "",
        "## Missing or left out",
        "",
    ]


def analyze(
    roots: list[Path],
    out: Path,
    last_k: int | None = 10,
    reps: int = 2000,
    include_unfinished: bool = False,
    compare: tuple[str, str] = ("annopref", "pebble"),
    command: str = "",
) -> dict:
    """Finds the runs under ``roots`` and writes the figures and ``results.md`` to ``out``.

    Returns ``{"grid", "aggregates", "improvement", "per_task", "problems"}``: ``aggregates[(teacher,
    method)]`` holds each aggregate's ``(estimate, low, high)`` and the task and run counts;
    ``improvement[teacher]`` is ``((estimate, low, high), tasks, runs_a, runs_b)``; ``per_task[(task,
    teacher, method)]`` is ``((estimate, low, high), runs)`` of the mean final score.
    """
    runs, problems = find_runs(roots)
    grid = Grid(runs, last_k, include_unfinished)
    problems = problems + grid.problems()
    aggregates, improvement, per_task = {}, {}, {}
    for teacher in grid.teachers:
        for method in grid.methods:
            matrix = grid.score_matrix(teacher, method)
            if matrix is not None:
                aggregates[(teacher, method)] = {
                    name: bootstrap_ci(fn, matrix, reps=reps) for name, fn in AGGREGATES.items()
                } | {"tasks": matrix.shape[1], "runs": matrix.shape[0]}
        x, y = (grid.score_matrix(teacher, m) if m in grid.methods else None for m in compare)
        if x is not None and y is not None:
            poi = bootstrap_ci(probability_of_improvement, x, y, reps=reps)
            improvement[teacher] = (poi, x.shape[1], x.shape[0], y.shape[0])
        for task in grid.tasks:
            for method in grid.methods:
                scores = np.array(list(grid.final_scores(task, teacher, method).values()))
                if scores.size:
                    per_task[(task, teacher, method)] = (bootstrap_ci(mean, scores[:, None], reps=reps), scores.size)
    curves = {}
    for task in grid.tasks:
        for teacher in grid.teachers:
            for method in grid.methods:
                cell = [r for r in grid.cell(task, teacher, method) if len(r.steps)]
                if cell:
                    curves[(task, teacher, method)] = curve(cell, reps)
    out.mkdir(parents=True, exist_ok=True)
    plot_curves(grid, curves, out / "figure1_curves.png", x="step")
    plot_optimality_gap(grid, aggregates, out / "figure2_optimality_gap.png")
    plot_curves(grid, curves, out / "score_vs_labels.png", x="labels")
    write_results(grid, aggregates, improvement, per_task, problems, compare, command, out / "results.md")
    return {
        "grid": grid,
        "aggregates": aggregates,
        "improvement": improvement,
        "per_task": per_task,
        "problems": problems,
    }


def _last_k(text: str) -> int | None:
    if text == "all":
        return None
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer or 'all', got {text!r}")
    return int(text)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(
        prog="analyze.py", description=__doc__.split("\n", 1)[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "run_dirs", nargs="+", type=Path, metavar="RUN_DIR", help="directories searched for runs (e.g. runs/paper_grid)"
    )
    parser.add_argument("--out", type=Path, default=Path("analysis"), help="output directory (default: analysis)")
    parser.add_argument(
        "--last-k",
        type=_last_k,
        default=10,
        metavar="K",
        help="final score = mean of the last K evaluations, or 'all' (default: 10)",
    )
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap replicates (default: 2000)")
    parser.add_argument(
        "--include-unfinished",
        action="store_true",
        help="give unfinished runs a final score from their evaluations so far",
    )
    parser.add_argument(
        "--compare",
        nargs=2,
        default=("annopref", "pebble"),
        metavar=("A", "B"),
        help="the probability of improvement P(A > B) (default: annopref pebble)",
    )
    args = parser.parse_args(argv)
    if args.reps < 1:
        parser.error(f"--reps must be >= 1, got {args.reps}")
    command = shlex.join(["python", "recipes/analyze.py", *argv])
    try:
        result = analyze(
            args.run_dirs, args.out, args.last_k, args.reps, args.include_unfinished, tuple(args.compare), command
        )
    except AnalysisError as err:
        parser.error(str(err))
    for problem in result["problems"]:
        print(f"note: {problem}", file=sys.stderr)
    grid = result["grid"]
    print(
        f"{len(grid.runs)} runs ({len(grid.final)} with a final score); wrote figure1_curves.png, "
        f"figure2_optimality_gap.png, score_vs_labels.png, results.md to {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
