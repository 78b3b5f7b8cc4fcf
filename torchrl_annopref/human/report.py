"""What labelling cost the people of a run: ``python -m torchrl_annopref.human.report RUN_DIR [--out DIR]``.

Reads the answers' costs from the run's queue (:meth:`QueryQueue.label_costs`) and writes
``label_cost.md`` (tables) and ``label_cost.png`` (the figures over the course of the labelling).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
from pathlib import Path

from torchrl_annopref.human.queue import QueryQueue

__all__ = ["summarize_label_costs", "write_label_cost_report"]


def _quantile(values: list[float], q: float) -> float:
    """The ``q`` quantile by linear interpolation between order statistics (numpy's default); NaN if empty."""
    if not values:
        return math.nan
    ordered = sorted(values)
    pos = q * (len(ordered) - 1)
    low = math.floor(pos)
    high = min(low + 1, len(ordered) - 1)
    return ordered[low] + (ordered[high] - ordered[low]) * (pos - low)


def _ratio(num: float, den: float) -> float:
    return num / den if den else math.nan


def summarize_label_costs(costs: list[dict]) -> dict:
    """The cost of a set of answers (:meth:`QueryQueue.label_costs`'s dicts), skips left out.

    Returns ``{"labels", "seconds_median", "seconds_p90", "seconds_per_mark", "toggles_per_label",
    "with_proposals", "precision", "recall"}``: seconds from first shown to answered (median and
    90th percentile over the answers whose showing was recorded), seconds per mark (the median
    over marked answers of seconds / marks), mark toggles per label (mean over the answers that
    counted them), and, over the answers shown proposals, the proposals' precision (proposed steps
    kept / proposed) and recall (proposed steps kept / final marks), pooled over answers. NaN
    where no answer has what a figure needs.

    Examples:
        >>> from torchrl_annopref.human.report import summarize_label_costs
        >>> costs = [dict(choice="left", seconds=10.0, marks=2, toggles=3, proposals_shown=True, proposed=4,
        ...               proposals_kept=2, proposals_removed=2, marks_added=0),
        ...          dict(choice="right", seconds=30.0, marks=3, toggles=1, proposals_shown=False, proposed=None,
        ...               proposals_kept=0, proposals_removed=0, marks_added=3),
        ...          dict(choice="skip", seconds=2.0, marks=0, toggles=0, proposals_shown=False, proposed=None,
        ...               proposals_kept=0, proposals_removed=0, marks_added=0)]
        >>> s = summarize_label_costs(costs)
        >>> s["labels"], s["seconds_median"], s["seconds_per_mark"], s["toggles_per_label"], s["precision"], s["recall"]
        (2, 20.0, 7.5, 2.0, 0.5, 1.0)
    """
    answers = [c for c in costs if c["choice"] != "skip"]
    seconds = [c["seconds"] for c in answers if c["seconds"] is not None]
    per_mark = [c["seconds"] / c["marks"] for c in answers if c["seconds"] is not None and c["marks"]]
    toggles = [c["toggles"] for c in answers if c["toggles"] is not None]
    assisted = [c for c in answers if c["proposals_shown"]]
    kept = sum(c["proposals_kept"] for c in assisted)
    return {
        "labels": len(answers),
        "seconds_median": statistics.median(seconds) if seconds else math.nan,
        "seconds_p90": _quantile(seconds, 0.9),
        "seconds_per_mark": statistics.median(per_mark) if per_mark else math.nan,
        "toggles_per_label": statistics.fmean(toggles) if toggles else math.nan,
        "with_proposals": len(assisted),
        "precision": _ratio(kept, sum(c["proposed"] for c in assisted)),
        "recall": _ratio(kept, sum(c["proposals_kept"] + c["marks_added"] for c in assisted)),
    }


def _cell(value) -> str:
    if isinstance(value, float):
        return "–" if math.isnan(value) else f"{value:.3g}"
    return str(value)


_COLUMNS = [
    ("labels", "labels"),
    ("seconds_median", "s / label (median)"),
    ("seconds_p90", "s / label (p90)"),
    ("seconds_per_mark", "s / mark"),
    ("toggles_per_label", "toggles / label"),
    ("with_proposals", "with proposals"),
    ("precision", "proposal precision"),
    ("recall", "proposal recall"),
]


def write_label_cost_report(run_dir: str | os.PathLike, out: str | os.PathLike | None = None) -> Path:
    """Writes ``label_cost.md`` and ``label_cost.png`` for ``run_dir`` into ``out`` (default
    ``RUN_DIR/human``) and returns the markdown's path: the whole run, each round (the
    trainer's round number; ``-`` for queries published outside a round) and each labeller,
    and a figure of seconds and toggles per answer in answer order and of the proposals'
    precision and recall per round."""
    costs = QueryQueue(run_dir).label_costs()
    out = Path(out) if out is not None else Path(run_dir) / "human"
    out.mkdir(parents=True, exist_ok=True)
    rows = [("all", summarize_label_costs(costs))]
    rounds = sorted({c["round"] for c in costs}, key=lambda r: (r is None, r if r is not None else 0))
    rows += [
        (f"round {'-' if r is None else r + 1}", summarize_label_costs([c for c in costs if c["round"] == r]))
        for r in rounds
    ]
    rows += [
        (f"labeller {name}", summarize_label_costs([c for c in costs if c["labeller"] == name]))
        for name in sorted({c["labeller"] for c in costs})
    ]
    lines = [
        f"# Label cost: {Path(run_dir).name}",
        "",
        f"{len(costs)} answers ({sum(c['choice'] == 'skip' for c in costs)} skips, left out below). "
        "Seconds run from when the app first showed the query to that labeller to the answer; toggles are the "
        "mark flips the page counted; precision and recall compare the model's proposals with the final marks "
        f"of the answers shown them. Made by `python -m torchrl_annopref.human.report {Path(run_dir).name}`.",
        "",
        "| | " + " | ".join(title for _, title in _COLUMNS) + " |",
        "|---|" + "---|" * len(_COLUMNS),
    ]
    lines += [f"| {name} | " + " | ".join(_cell(s[key]) for key, _ in _COLUMNS) + " |" for name, s in rows]
    lines += ["", "![label cost](label_cost.png)", ""]
    _plot(costs, rounds, out / "label_cost.png")
    path = out / "label_cost.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def _plot(costs: list[dict], rounds: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    answers = [c for c in costs if c["choice"] != "skip"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    timed = [(i, c["seconds"]) for i, c in enumerate(answers) if c["seconds"] is not None]
    axes[0].plot([i for i, _ in timed], [s for _, s in timed], "o", ms=3)
    axes[0].set(title="seconds per label", xlabel="answer")
    counted = [(i, c["toggles"]) for i, c in enumerate(answers) if c["toggles"] is not None]
    axes[1].plot([i for i, _ in counted], [t for _, t in counted], "o", ms=3)
    axes[1].set(title="mark toggles per label", xlabel="answer")
    per_round = [(r, summarize_label_costs([c for c in answers if c["round"] == r])) for r in rounds]
    xs = [i for i, _ in enumerate(per_round)]
    axes[2].plot(xs, [s["precision"] for _, s in per_round], "o-", label="precision")
    axes[2].plot(xs, [s["recall"] for _, s in per_round], "s-", label="recall")
    axes[2].set(title="proposals against final marks", xlabel="round", ylim=(0, 1.05))
    axes[2].set_xticks(xs, ["-" if r is None else str(r + 1) for r, _ in per_round])
    axes[2].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_annopref.human.report",
        description="What labelling cost the people of a run: tables and a figure.",
    )
    parser.add_argument("run_dir", help="the run directory the labelling app served")
    parser.add_argument("--out", default=None, help="where to write label_cost.md and .png (default RUN_DIR/human)")
    args = parser.parse_args(argv)
    if not (Path(args.run_dir) / "human").is_dir():
        parser.error(f"{args.run_dir} has no human/ folder: no labelling app has served this run directory.")
    print(write_label_cost_report(args.run_dir, args.out))


if __name__ == "__main__":
    main()
