#!/usr/bin/env python
"""Marking at a person's pace, simulated: how many clicks the model's proposed marks save, and what
accepting them unchecked does to the learned reward.

    python benchmarks/bench_assisted_marking.py                    # 3 tasks x 5 seeds x 6 variants: ~6 min, 2 shared cores
    python benchmarks/bench_assisted_marking.py --markdown assisted_marking.md
    python benchmarks/bench_assisted_marking.py --condition "contribution a1=1" --fixed-updates 300 --variants checked

Runs the reward-learning benchmark (``recipes/reward_benchmark.py``: its data, its rounds, its
training and scores) with the ``contribution`` loss under the oracle teacher, the label budgets
25 / 50 / 100 / 300 as its rounds, and a scripted person in the benchmark's ``labeller`` hook. The
person's intended marks are the ground-truth oracle's (10 % of the steps of each segment). In every
round but the first the reward model as trained so far proposes marks
(:func:`torchrl_annopref.teachers.propose_marks`), either for its own predicted preference (what
the app can show before the person answers) or for the person's label (proposals redrawn once the
preference is given).

- **Checked**: the person starts from the proposals and toggles steps until the marks are the
  intent: |proposals Δ intent| toggles a label, against |intent| from an empty timeline. The stored
  marks are the intent, so training is the reward benchmark's ``contribution`` run, unchanged.
- **Unchecked with probability p**: for each annotated label of a round with proposals, the person
  keeps the proposals as they are with probability p (0.5 or 1), else corrects them to the intent.
  The learned reward's held-out accuracy and per-step correlation against p = 0 (and PEBBLE, no
  marks) show the bias an assistant can introduce.

Both mark k steps a segment, so with h of the k proposed steps intended, a label takes 2(k − h)
toggles instead of k: the cut is 2 · precision − 1, and proposals save clicks only above a
precision of 0.5 (a 40 % cut needs 0.7).

``--condition``, ``--fixed-updates`` and ``--paper-model`` change the marked runs' loss and how the
reward model trains (PEBBLE's runs train the same way); ``--variants`` runs a subset. Prints the
tables and, with ``--markdown``, writes them to a file. Seeds pair everything: a seed gives every
variant the same queries, labels, intents and initial weights.
"""

from __future__ import annotations

import argparse
import multiprocessing
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from benchmarks._common import machine_line
from recipes import reward_benchmark as rb
from recipes.reward_report import METRICS
from torchrl_annopref import PreferenceKeys
from torchrl_annopref.evaluation import format_ci, mean_ci
from torchrl_annopref.teachers import PROPOSAL_PREFERENCES, MarkRestrictions, propose_marks

BUDGETS = (25, 50, 100, 300)
CONDITION = "contribution"
#: The person's intent is the benchmark's oracle marks; proposals are as many.
RESTRICTIONS = rb.MARKS["oracle"][1]


@dataclass(frozen=True)
class Variant:
    """Who gives the marks: no one (PEBBLE), or the scripted person in the reward benchmark's labeller hook."""

    accept_prob: float | None = None  # None: PEBBLE, no marks; 0: checked; > 0: unchecked with this probability
    accept_preference: str = "predicted"  # which proposals an unchecked person keeps


VARIANTS = {
    "pebble": Variant(),
    "checked": Variant(0.0),
    **{f"unchecked p={p} {mode}": Variant(p, mode) for mode in PROPOSAL_PREFERENCES for p in (0.5, 1.0)},
}


class SimulatedLabeller:
    """The person at the app, scripted: its intended marks are the queries' marks when it is called.

    Called as the reward benchmark's ``labeller(labelled, ensemble)``. The first call (round) gets no
    proposals; later ones get both kinds (``"predicted"`` and ``"given"`` preference) from the
    reward model. For every kind it counts, over the annotated labels, the toggles from the
    proposals to the intent (|P Δ I|), the proposals kept (|P ∩ I|) and made (|P|); ``intended``
    (|I|) is the count from an empty timeline. With ``accept_prob`` p > 0 each annotated label of a
    round with proposals keeps the ``accept_preference`` proposals with probability p (drawn from
    ``seed``) and those become its stored marks. One dict of counts per call in :attr:`rounds`.
    """

    def __init__(
        self,
        accept_prob: float = 0.0,
        accept_preference: str = "predicted",
        *,
        seed: int = 0,
        restrictions: MarkRestrictions = RESTRICTIONS,
    ):
        self.accept_prob = accept_prob
        self.accept_preference = accept_preference
        self.restrictions = restrictions
        self.generator = torch.Generator().manual_seed(seed)
        self.rounds: list[dict] = []

    def __call__(self, labelled, reward_model):
        keys = PreferenceKeys()
        entries = keys.segment_entries("explanation")
        intent = torch.stack([labelled.get(k) for k in entries], 1)  # [N, 2, T]
        annotated = labelled.get(keys.annotated)
        a = annotated[:, None, None]
        counts = {
            "queries": labelled.shape[0],
            "annotated": int(annotated.sum()),
            "intended": int((intent & a).sum()),
            "shown": bool(self.rounds),
        }
        proposals = {}
        for mode in PROPOSAL_PREFERENCES:
            p = (
                propose_marks(reward_model, labelled, self.restrictions, preference=mode)
                if self.rounds
                else torch.zeros_like(intent)
            )
            proposals[mode] = p
            counts[f"{mode}_toggles"] = int(((p ^ intent) & a).sum())
            counts[f"{mode}_kept"] = int((p & intent & a).sum())
            counts[f"{mode}_proposed"] = int((p & a).sum())
        counts["accepted"] = 0
        if self.accept_prob > 0 and self.rounds:
            accept = (torch.rand(labelled.shape[0], generator=self.generator) < self.accept_prob) & annotated
            final = torch.where(accept[:, None, None], proposals[self.accept_preference], intent)
            for i, key in enumerate(entries):
                labelled.set(key, final[:, i])
            counts["accepted"] = int(accept.sum())
        self.rounds.append(counts)
        return labelled


@dataclass(frozen=True)
class Protocol:
    """The marked runs' loss (a reward-benchmark condition) and how the reward model trains."""

    condition: str = CONDITION
    fixed_updates: int | None = None  # None: the benchmark's rule (until 97 %, about 50 updates a round)
    paper_model: bool = False

    def grid(self, tasks) -> rb.Grid:
        """The reward benchmark's default model (one member of 2x64) unless ``paper_model``."""
        g = rb.Grid(tasks=list(tasks), seeds=1, budgets=list(BUDGETS), conditions=[self.condition])
        if self.fixed_updates is not None:
            g.fixed_updates, g.steps_per_round = True, self.fixed_updates
        if self.paper_model:
            g.use_paper_model()
        return g


def run_variant(
    task_name: str, task: rb.TaskData, seed: int, variant: str, protocol: Protocol = Protocol(), budgets=BUDGETS
) -> list[dict]:
    """One reward-benchmark run under ``variant``: its rows (one per budget), with the person's counts."""
    v = VARIANTS[variant]
    labeller = (
        None if v.accept_prob is None else SimulatedLabeller(v.accept_prob, v.accept_preference, seed=10_000 + seed)
    )
    condition = "pebble" if v.accept_prob is None else protocol.condition
    job = rb.Job(task_name, "oracle", condition, seed, tuple(budgets))
    rows = rb.run_job(job, protocol.grid([task_name]), task, labeller=labeller)
    for i, row in enumerate(rows):
        row["variant"] = variant
        if labeller is not None:
            if len(labeller.rounds) != len(rows):  # the oracle teacher labels every pair: one call a budget
                raise RuntimeError(f"{len(labeller.rounds)} labelling calls for {len(rows)} budgets")
            row.update(labeller.rounds[i])
    return rows


_WORKER: dict = {}


def _init_worker(protocol: Protocol) -> None:
    torch.set_num_threads(1)
    _WORKER["protocol"], _WORKER["tasks"] = protocol, {}


def _run_in_worker(job: tuple[str, int, str]) -> list[dict]:
    task_name, seed, variant = job
    tasks = _WORKER["tasks"]
    if task_name not in tasks:
        tasks[task_name] = rb.TaskData.load(task_name)
    return run_variant(task_name, tasks[task_name], seed, variant, _WORKER["protocol"])


def run_all(tasks, seeds: int, workers: int, protocol: Protocol, variants=tuple(VARIANTS)) -> list[dict]:
    """Every (task, seed, variant) run, ``workers`` at a time; their rows."""
    todo = [(t, s, v) for t in tasks for v in variants for s in range(seeds)]
    rows = []
    with multiprocessing.get_context("spawn").Pool(workers, _init_worker, (protocol,)) as pool:
        for i, job_rows in enumerate(pool.imap_unordered(_run_in_worker, todo), 1):
            rows += job_rows
            print(f"\r[{i}/{len(todo)}]", end="", flush=True, file=sys.stderr)
    print(file=sys.stderr)
    return rows


# -- tables -------------------------------------------------------------------------------
def _per_seed(rows, fn, **where) -> dict[tuple[str, int], float]:
    """{(task, seed): fn(row)} over the rows matching ``where``."""
    return {(r["task"], r["seed"]): fn(r) for r in rows if all(r[k] == v for k, v in where.items())}


def _ci(values: dict[tuple[str, int], float], tasks) -> tuple[float, float, float] | None:
    """Mean over tasks of the mean over seeds, with a 95% bootstrap interval stratified by task."""
    return mean_ci([[v for (t, _), v in sorted(values.items()) if t == task] for task in tasks]) if tasks else None


def _fmt(ci, digits=2, signed=False) -> str:
    return "" if ci is None else format_ci(ci, digits=digits, signed=signed)


def toggle_table(rows, tasks) -> list[str]:
    """Toggles per annotated label of each round, from nothing and from each kind of proposals."""
    checked = [r for r in rows if r["variant"] == "checked"]
    lines = [
        "| task | labels | from nothing | from proposals, predicted preference | cut | "
        "from proposals, given preference | cut | precision (= recall), predicted / given |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for scope in [*([[t] for t in tasks] if len(tasks) > 1 else []), list(tasks)]:
        name = scope[0] if len(scope) == 1 else "all tasks"
        for budget in BUDGETS:
            where = [r for r in checked if r["labels"] == budget and r["task"] in scope]
            if not where:
                continue
            cells = [_fmt(_ci(_per_seed(where, lambda r: r["intended"] / r["annotated"]), scope))]
            for mode in PROPOSAL_PREFERENCES:
                cells.append(_fmt(_ci(_per_seed(where, lambda r, m=mode: r[f"{m}_toggles"] / r["annotated"]), scope)))
                cells.append(
                    _fmt(_ci(_per_seed(where, lambda r, m=mode: 1 - r[f"{m}_toggles"] / r["intended"]), scope))
                )
            shown = all(r["shown"] for r in where)
            precision = [
                _ci(_per_seed(where, lambda r, m=mode: r[f"{m}_kept"] / r[f"{m}_proposed"]), scope) if shown else None
                for mode in PROPOSAL_PREFERENCES
            ]
            recall_equal = all(r[f"{m}_proposed"] == r["intended"] for r in where for m in PROPOSAL_PREFERENCES)
            cells.append(
                " / ".join(f"{p[0]:.2f}" for p in precision) + ("" if recall_equal else " (recall differs)")
                if shown
                else "none shown"
            )
            lines.append(f"| {name} | {budget} | " + " | ".join(cells) + " |")
    return lines


def bias_table(rows, tasks, metric: str) -> list[str]:
    """``metric`` per variant and budget (mean over tasks), and each variant minus ``checked``, paired by seed."""
    lines = [
        "| variant | "
        + " | ".join(f"{b} labels" for b in BUDGETS)
        + f" | − checked, mean over {BUDGETS[1]}–{BUDGETS[-1]} labels |",
        "|---|" + "---|" * (len(BUDGETS) + 1),
    ]
    checked = {b: _per_seed(rows, lambda r: r[metric], variant="checked", labels=b) for b in BUDGETS}
    for variant in [v for v in VARIANTS if any(r["variant"] == v for r in rows)]:
        cells = [_fmt(_ci(_per_seed(rows, lambda r: r[metric], variant=variant, labels=b), tasks), 3) for b in BUDGETS]
        if variant == "checked":
            cells.append("")
        else:
            diffs = {}
            for b in BUDGETS[1:]:  # the first round has no proposals
                own = _per_seed(rows, lambda r: r[metric], variant=variant, labels=b)
                for key in own.keys() & checked[b].keys():
                    diffs.setdefault(key, []).append(own[key] - checked[b][key])
            cells.append(_fmt(_ci({k: float(np.mean(v)) for k, v in diffs.items()}, tasks), 3, signed=True))
        lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    return lines


def accepted_share(rows) -> str:
    """The share of a round's annotated labels that unchecked persons kept unchanged (after the first round)."""
    parts = []
    for variant in VARIANTS:
        where = [r for r in rows if r["variant"] == variant and r.get("shown")]
        if where and VARIANTS[variant].accept_prob:
            share = sum(r["accepted"] for r in where) / sum(r["annotated"] for r in where)
            parts.append(f"{variant}: {share:.2f}")
    return ", ".join(parts)


def report(rows, tasks, command: str, seconds: float | None = None) -> str:
    """The markdown page: the toggles table (from the ``checked`` runs) and the bias tables (if other variants ran)."""
    seeds = len({r["seed"] for r in rows})
    lines = [
        f"# Proposed marks, simulated\n\nMade by `{command}`: {len(tasks)} task(s) ({', '.join(tasks)}), "
        f"{seeds} seeds" + (f", {seconds / 60:.1f} min wall" if seconds is not None else "") + ".",
        "Intervals: 95 % bootstrap over seeds, stratified by task. A row at B labels is the round that "
        "brings the run to B labels (its proposals come from the model trained on the rounds before).\n",
    ]
    if any(r["variant"] == "checked" for r in rows):
        lines += [
            "## Mark toggles per annotated label\n",
            *toggle_table(rows, tasks),
            "",
            "`cut`: 1 − toggles from proposals / toggles from nothing. Precision: the share of proposed steps "
            "the person meant to mark; both mark as many steps, so recall is the same number and the cut "
            "is 2 · precision − 1.\n",
        ]
    if {r["variant"] for r in rows} - {"checked"}:
        for metric, title in METRICS.items():
            lines += [f"## Accepting proposals unchecked: {title}\n", *bias_table(rows, tasks, metric), ""]
        share = accepted_share(rows)
        if share:
            lines.append(f"Share of annotated labels kept unchecked (rounds with proposals): {share}.\n")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(rb.TASKS))
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--workers", type=int, default=2, help="parallel runs (one thread each). Default 2")
    parser.add_argument(
        "--condition",
        default=CONDITION,
        choices=sorted(rb.ALL_CONDITIONS),
        help=f"the marked runs' loss, a reward-benchmark condition. Default {CONDITION}",
    )
    parser.add_argument("--fixed-updates", type=int, help="exactly this many updates a round instead of until 97%%")
    parser.add_argument("--paper-model", action="store_true", help="the paper's reward model (3 x 300 x 3)")
    parser.add_argument(
        "--variants",
        nargs="+",
        choices=list(VARIANTS),
        default=list(VARIANTS),
        help="run these only (the toggles need 'checked', the bias tables compare with it)",
    )
    parser.add_argument("--markdown", type=Path, help="also write the tables to this file")
    args = parser.parse_args(argv)
    for task in args.tasks:
        rb.trajectory_path(task)
    given = list(argv if argv is not None else sys.argv[1:])
    kept = [a for i, a in enumerate(given) if a != "--markdown" and (i == 0 or given[i - 1] != "--markdown")]
    command = shlex.join(["python", "benchmarks/bench_assisted_marking.py", *kept])
    print(machine_line())
    start = time.perf_counter()
    protocol = Protocol(args.condition, args.fixed_updates, args.paper_model)
    rows = run_all(args.tasks, args.seeds, args.workers, protocol, args.variants)
    text = report(rows, args.tasks, command, time.perf_counter() - start)
    print(text)
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(text)
        print(f"wrote {args.markdown}")


if __name__ == "__main__":
    main()
