"""The RL benchmark's grid and its result files (``recipes/rl_benchmark.py`` runs it, ``recipes/rl_report.py``
reports it): the protocols, each a sweep of ``recipes/sweeps/``, and their conditions (``recipes/rl_condition/``);
where a cell runs; a finished run's row of ``docs/results/<protocol>.csv`` and its evaluations, the rows of
``<protocol>_evals.csv`` beside it, written as each run ends and read back."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from recipes.runs import AnalysisError, Run
from torchrl_annopref.evaluation import by_seed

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
#: The curves CSV's columns from ``runs.EVAL_EXTRAS``: the learned reward's eval return, SAC's alpha and the
#: reward's quality.
EXTRA_FIELDS = {
    "learned_return": "eval/learned_return",
    "alpha": "alpha",
    **{q: f"reward_quality/{q}" for q in QUALITY},
}
EVAL_FIELDS = ["task", "condition", "seed", "step", "labels", "score", *EXTRA_FIELDS]
FRAME_SKIP = 4  # the sweep's preset (quick) action repeat: the curves' x axis is agent steps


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
    """The CSV row of a finished run (:func:`runs.load_run`); raises :class:`AnalysisError` if it is not finished."""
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
    """The curves CSV beside ``results`` as :class:`runs.Run` objects, one per (task, condition, seed),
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


def seed_values(rows, metric, condition, tasks) -> dict[str, dict[int, float]]:
    """Per task, ``{seed: value}`` of the runs of ``condition`` that have the measure (not NaN)."""
    return {t: by_seed(rows, metric, task=t, condition=condition) for t in tasks}


def has_measure(rows: list[dict], metric: str, condition: str) -> bool:
    """Whether a row of ``condition`` has the measure (a number, not NaN)."""
    return any(r["condition"] == condition and np.isfinite(r.get(metric, np.nan)) for r in rows)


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
