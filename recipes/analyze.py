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
The statistics are :mod:`torchrl_annopref.evaluation`'s (rliable's estimators, stratified bootstrap).
"""

from __future__ import annotations

import argparse
import csv
import math
import shlex
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from omegaconf import OmegaConf

from recipes.reward_learning import METHODS
from torchrl_annopref.evaluation import AGGREGATES, bootstrap_ci, mean, probability_of_improvement
from torchrl_annopref.teachers import PRESETS

TEACHERS = tuple(PRESETS)  # B-Pref's presets, in the paper's order
AGGREGATE_LABELS = {"mean": "mean", "median": "median", "iqm": "IQM", "optimality_gap": "optimality gap"}
# Config keys that differ between the runs of one grid by design; any other difference is reported.
#: Columns kept at each evaluation besides the score: the learned reward's return, SAC's entropy weight and
#: the learned reward's quality on the agent's recent data (``reward_quality/*``, sac_annopref.py).
EVAL_EXTRAS = (
    "eval/learned_return",
    "alpha",
    "reward_quality/pearson",
    "reward_quality/spearman",
    "reward_quality/accuracy",
)
PER_RUN_KEYS = {
    "run_dir",
    "expert_out",
    "seed",
    "env.seed",
    "env.eval_seed",
    "env.name",
    "feedback.teacher",
    "method",
    "resume",
    "threads",
}


class AnalysisError(Exception):
    """Input that cannot be analysed; the message names the file."""


@dataclass
class Run:
    """One run: its grid point, its evaluations (``steps``, ``scores``, ``labels``) and how far it got."""

    path: Path
    task: str
    teacher: str
    method: str
    seed: int
    total_frames: int
    frame_skip: int
    config: dict
    last_step: int = 0
    steps: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    labels: np.ndarray = field(default_factory=lambda: np.zeros(0))
    #: per evaluation, the :data:`EVAL_EXTRAS` columns the run logged (NaN where a row left one empty)
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def key(self) -> tuple[str, str, str, int]:
        return self.task, self.teacher, self.method, self.seed

    @property
    def name(self) -> str:
        return f"{self.task}/{self.teacher}/{self.method}/seed{self.seed}"

    @property
    def finished(self) -> bool:
        return self.last_step >= self.total_frames

    def final_score(self, last_k: int | None) -> float | None:
        """Mean score of the last ``last_k`` evaluations (``None``: all); ``None`` without any."""
        if len(self.scores) == 0:
            return None
        return float(self.scores[-last_k:].mean() if last_k else self.scores.mean())


def _flatten(node, prefix: str = "") -> dict:
    if isinstance(node, dict):
        out = {}
        for key, value in node.items():
            out.update(_flatten(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: node}


def read_config(path: Path) -> dict:
    """The run's resolved ``config.yaml``, flattened to ``{"env.name": ..., ...}``."""
    try:
        cfg = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    except Exception as err:  # yaml and omegaconf raise many kinds
        raise AnalysisError(f"{path}: cannot read the run's config ({err})") from err
    flat = _flatten(cfg) if isinstance(cfg, dict) else {}
    needed = ("env.name", "feedback.teacher", "method", "seed", "collector.total_frames")
    missing = [key for key in needed if key not in flat]
    if missing:
        raise AnalysisError(f"{path}: not a config of recipes/sac_annopref.py (no {', '.join(missing)})")
    return flat


def _number(text: str) -> float:
    return float(text) if text != "" else math.nan


def read_metrics(path: Path, run: Run) -> None:
    """Fills ``run`` from ``metrics.csv``: its evaluations, labels and last step.

    A resumed run logs again from its checkpoint's step, so a row whose step is not above the one
    before replaces the rows from that step on. A cut-off last line (a run killed while writing) is
    skipped; any other unreadable row is an error.
    """
    try:
        with path.open(newline="") as f:
            lines = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise AnalysisError(f"{path}: cannot read ({err})") from err
    if not lines or "step" not in lines[0] or "eval/score" not in lines[0]:
        raise AnalysisError(
            f"{path}: not a metrics.csv of recipes/sac_annopref.py (no 'step' and 'eval/score' columns)"
        )
    header = lines[0]
    col = {name: header.index(name) for name in ("step", "eval/score", "feedback/labels") if name in header}
    extras = [name for name in EVAL_EXTRAS if name in header]
    extra_cols = [header.index(name) for name in extras]
    rows: list[tuple[int, float, float, tuple[float, ...]]] = []
    for number, line in enumerate(lines[1:], start=2):
        try:
            if len(line) != len(header):
                raise ValueError(f"{len(line)} fields, the header has {len(header)}")
            step = int(float(line[col["step"]]))
            score = _number(line[col["eval/score"]])
            labels = _number(line[col["feedback/labels"]]) if "feedback/labels" in col else math.nan
            extra = tuple(_number(line[i]) for i in extra_cols)
            if math.isinf(score):
                raise ValueError(f"eval/score is {score}")
        except ValueError as err:
            if number == len(lines):
                run.notes.append(f"{path}: cut-off last line {number} skipped")
                break
            raise AnalysisError(f"{path}, line {number}: cannot read the row ({err})") from err
        while rows and rows[-1][0] >= step:
            rows.pop()
        rows.append((step, score, labels, extra))
    labels_so_far, evals = 0.0, []
    for step, score, labels, extra in rows:
        labels_so_far = labels if not math.isnan(labels) else labels_so_far
        if not math.isnan(score):
            evals.append((step, score, labels_so_far, extra))
    run.last_step = rows[-1][0] if rows else 0
    if evals:
        steps, scores, labels, extra = zip(*evals)
        run.steps, run.scores, run.labels = np.array(steps), np.array(scores), np.array(labels)
        run.extras = {name: np.array([e[i] for e in extra]) for i, name in enumerate(extras)}


def method_label(cfg: dict) -> str:
    """The run's method; for ``method=annopref`` named after its loss variant or control, so the
    variants of docs/results.md are told apart (``structural-only``, ``annopref-contribution``,
    ``+random-marks``); `` (standardized reward)`` where SAC saw the standardised learned reward."""
    suffix = " (standardized reward)" if cfg.get("reward.standardize") and cfg["method"] != "sac" else ""
    return _loss_label(cfg) + suffix


def _loss_label(cfg: dict) -> str:
    method = str(cfg["method"])
    if method != "annopref":
        return method
    coef = cfg.get("reward.annotation_coef")  # the stored config is what ran (recipes/method/*.yaml)
    if coef is not None and float(coef) == 0:
        return "structural-only" if cfg.get("reward.structural_scope") == "all" else "annopref (a1=0)"
    name = "annopref-contribution" if cfg.get("reward.explanation") == "contribution" else "annopref"
    return name + ("+random-marks" if cfg.get("feedback.oracle") == "random" else "")


def load_run(directory: Path) -> Run:
    """The run in ``directory`` (``config.yaml`` and ``metrics.csv``)."""
    cfg = read_config(directory / "config.yaml")
    run = Run(
        directory,
        str(cfg["env.name"]),
        str(cfg["feedback.teacher"]),
        method_label(cfg),
        int(cfg["seed"]),
        int(cfg["collector.total_frames"]),
        int(cfg.get("env.frame_skip") or 1),
        cfg,
    )
    read_metrics(directory / "metrics.csv", run)
    return run


def name_budgets(runs: list[Run]) -> None:
    """Where runs of one method have different label budgets (``feedback.max``), names each budget:
    ``annopref-contribution (50 labels)``; a method with one budget keeps its plain name."""
    budgets = defaultdict(set)
    for run in runs:
        budgets[run.method].add(run.config.get("feedback.max"))
    for run in runs:
        if len(budgets[run.method]) > 1:
            run.method = f"{run.method} ({run.config.get('feedback.max')} labels)"


def find_runs(roots: list[Path]) -> tuple[list[Run], list[str]]:
    """Every run under ``roots`` and the problems found on the way (directories without a config)."""
    problems: list[str] = []
    found: set[Path] = set()
    for root in roots:
        if not root.is_dir():
            raise AnalysisError(f"{root}: no such directory")
        for csv_path in root.rglob("metrics.csv"):
            if not any(part.startswith(".") for part in csv_path.relative_to(root).parts):
                found.add(csv_path.parent.resolve())
    runs: list[Run] = []
    for directory in sorted(found):
        if not (directory / "config.yaml").is_file():
            problems.append(f"{directory}: metrics.csv without config.yaml, not analysed")
            continue
        runs.append(load_run(directory))
    name_budgets(runs)
    if not runs:
        raise AnalysisError(
            f"no runs found under {', '.join(map(str, roots))}: a run is a directory with metrics.csv and "
            "config.yaml, which recipes/sac_annopref.py writes into its run_dir"
        )
    by_key: dict[tuple, list[Run]] = defaultdict(list)
    for run in runs:
        by_key[run.key].append(run)
    duplicates = [
        f"{runs_[0].name}: {', '.join(str(r.path) for r in runs_)}" for runs_ in by_key.values() if len(runs_) > 1
    ]
    if duplicates:
        raise AnalysisError(
            "more than one run for a grid point (pass the directories of one sweep): " + "; ".join(duplicates)
        )
    return runs, problems


def ordered(values, preferred=()) -> list:
    """``values`` with the ``preferred`` ones first, in that order, then the rest sorted."""
    values = set(values)
    return [v for v in preferred if v in values] + sorted(values - set(preferred))


@dataclass
class Grid:
    """The runs of one analysis, indexed by grid point, and the final scores used for the aggregates."""

    runs: list[Run]
    last_k: int | None
    include_unfinished: bool = False

    def __post_init__(self):
        self.tasks = ordered({r.task for r in self.runs})
        self.teachers = ordered({r.teacher for r in self.runs}, TEACHERS)
        self.methods = ordered({r.method for r in self.runs}, METHODS)
        self.seeds = ordered({r.seed for r in self.runs})
        self.by_key = {r.key: r for r in self.runs}
        self.final: dict[tuple, float] = {}
        for run in self.runs:
            score = run.final_score(self.last_k)
            if score is not None and (run.finished or self.include_unfinished):
                self.final[run.key] = score

    def cell(self, task: str, teacher: str, method: str) -> list[Run]:
        """The runs of one (task, teacher, method), by seed."""
        return [
            self.by_key[(task, teacher, method, s)] for s in self.seeds if (task, teacher, method, s) in self.by_key
        ]

    def final_scores(self, task: str, teacher: str, method: str) -> dict[int, float]:
        return {
            s: self.final[(task, teacher, method, s)] for s in self.seeds if (task, teacher, method, s) in self.final
        }

    def tasks_for(self, teacher: str) -> list[str]:
        """The tasks on which every method of ``teacher`` with a final score has one: they are compared there."""
        methods = [m for m in self.methods if any(self.final_scores(t, teacher, m) for t in self.tasks)]
        return [t for t in self.tasks if methods and all(self.final_scores(t, teacher, m) for m in methods)]

    def score_matrix(self, teacher: str, method: str) -> np.ndarray | None:
        """Final scores ``[seeds, tasks]`` over :meth:`tasks_for`, on the seeds every one of those tasks has."""
        tasks = self.tasks_for(teacher)
        per_task = [self.final_scores(t, teacher, method) for t in tasks]
        seeds = sorted(set.intersection(*(set(s) for s in per_task))) if per_task else []
        if not seeds:
            return None
        return np.array([[scores[s] for scores in per_task] for s in seeds])

    def problems(self) -> list[str]:
        """What the grid (the product of the tasks, teachers, methods and seeds found) lacks."""
        out = []
        for task in self.tasks:
            for teacher in self.teachers:
                for method in self.methods:
                    have = {r.seed for r in self.cell(task, teacher, method)}
                    missing = [s for s in self.seeds if s not in have]
                    if len(missing) == len(self.seeds):
                        out.append(f"{task}/{teacher}/{method}: no run")
                    elif missing:
                        out.append(f"{task}/{teacher}/{method}: no run for seed {', '.join(map(str, missing))}")
        for run in self.runs:
            if len(run.scores) == 0:
                out.append(f"{run.name}: no evaluation yet (at step {run.last_step} of {run.total_frames})")
            elif not run.finished:
                used = "its last evaluations used" if self.include_unfinished else "no final score"
                out.append(f"{run.name}: unfinished, at step {run.last_step} of {run.total_frames} ({used})")
            out.extend(run.notes)
        for teacher in self.teachers:
            for method in self.methods:
                matrix = self.score_matrix(teacher, method)
                scored = sum(len(self.final_scores(t, teacher, method)) for t in self.tasks)
                used = 0 if matrix is None else matrix.size
                if scored > used:
                    out.append(
                        f"{teacher}/{method}: {scored - used} final score(s) left out of the aggregates, which "
                        "use the tasks every method of the teacher has and the seeds those tasks share"
                    )
        differing = sorted(
            k
            for k in {k for r in self.runs for k in r.config} - PER_RUN_KEYS
            if len({repr(r.config.get(k)) for r in self.runs}) > 1
        )
        if differing:
            out.append(f"the runs' configs differ in {', '.join(differing)}: are they one sweep?")
        return out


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


def counted(n: int, noun: str) -> str:
    """``n`` and ``noun``, plural unless n is 1: ``counted(1, "seed")`` is ``"1 seed"``."""
    return f"{n} {noun}" + "s" * (n != 1)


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


def fmt(estimate: tuple[float, float, float]) -> str:
    est, low, high = estimate
    return f"{est:.3f} [{low:.3f}, {high:.3f}]"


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
        "## Aggregates over tasks",
        "",
        "| teacher | method | tasks | runs per task | " + " | ".join(AGGREGATE_LABELS.values()) + " |",
        "|---|---|---|---|" + "---|" * len(AGGREGATE_LABELS),
    ]
    for (teacher, method), agg in aggregates.items():
        lines.append(
            f"| {teacher} | {method} | {agg['tasks']} | {agg['runs']} | "
            + " | ".join(fmt(agg[name]) for name in AGGREGATE_LABELS)
            + " |"
        )
    a, b = compare
    lines += [
        "",
        f"## Probability of improvement P({a} > {b})",
        "",
        f"| teacher | tasks | runs per task ({a} / {b}) | P({a} > {b}) |",
        "|---|---|---|---|",
    ]
    for teacher, (poi, tasks, runs_a, runs_b) in improvement.items():
        lines.append(f"| {teacher} | {tasks} | {runs_a} / {runs_b} | {fmt(poi)} |")
    if not improvement:
        lines.append(f"| (no teacher with final scores of both {a} and {b}) | | | |")
    lines += [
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
                f"{fmt(per_task[(task, teacher, m)][0])} ({per_task[(task, teacher, m)][1]})"
                if (task, teacher, m) in per_task
                else "–"
                for m in grid.methods
            ]
            lines.append(f"| {task} | {teacher} | " + " | ".join(cells) + " |")
    lines += [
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
    lines += [
        "",
        f"{len(grid.runs)} runs: {len(grid.tasks)} task(s), {len(grid.teachers)} teacher(s), "
        f"{len(grid.methods)} method(s), seeds {', '.join(map(str, grid.seeds))}.",
        "",
        "## Missing or left out",
        "",
    ]
    lines += [f"- {p}" for p in problems] or ["Nothing: every grid point has a finished run."]
    lines += ["", "## Command", "", "```bash", command, "```", ""]
    path.write_text("\n".join(lines))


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
