"""A sweep's runs as ``recipes/sac_annopref.py`` writes them, read back: one :class:`Run` per run directory
(``config.yaml`` and ``metrics.csv``), found under given directories, and the :class:`Grid` of a sweep's runs
indexed by (task, teacher, method, seed) with their final scores.

A run is grouped by task (``env.name``), teacher (``feedback.teacher``), method (``method``, named after its loss
variant: :func:`method_label`) and ``seed`` from its ``config.yaml``; its evaluations are the ``metrics.csv`` rows
with an ``eval/score`` (the labels at each evaluation are the last ``feedback/labels`` logged up to it). What
cannot be read raises :class:`AnalysisError`, naming the file.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from recipes.reward_learning import METHODS
from torchrl_annopref.teachers import PRESETS

TEACHERS = tuple(PRESETS)  # B-Pref's presets, in the paper's order
#: Columns kept at each evaluation besides the score: the learned reward's return, SAC's entropy weight and
#: the learned reward's quality on the agent's recent data (``reward_quality/*``, sac_annopref.py).
EVAL_EXTRAS = (
    "eval/learned_return",
    "alpha",
    "reward_quality/pearson",
    "reward_quality/spearman",
    "reward_quality/accuracy",
)
#: Config keys that differ between the runs of one grid by design; any other difference is reported.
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
