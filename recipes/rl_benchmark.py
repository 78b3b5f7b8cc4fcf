"""The RL benchmark: does a marked label save labels in RL?

    python recipes/rl_benchmark.py --protocol rl_benchmark_spread   # the grid on this machine, two runs at a time
    python recipes/rl_benchmark.py --seeds 1 --tasks walker-walk --conditions pebble contribution -- eval.every=1000
    python recipes/rl_benchmark.py --protocol rl_benchmark_spread --collect runs/rl_benchmark_spread  # rows from runs
    python recipes/rl_benchmark.py --protocol rl_benchmark_spread --report   # tables and figures from the CSVs

Two protocols, each a sweep of ``recipes/sweeps/`` with its own CSVs, so their rows never mix:
``rl_benchmark`` (the first grid: all 100 labels in rounds of 20 by step 8000; PEBBLE, the ``contribution``
loss with 100 and 50 labels, its random-marks control, the same loss with the reward SAC sees standardised,
the paper's loss) and ``rl_benchmark_spread`` (every budget in 10 rounds 5000 steps apart, from step 2000 to
47000; PEBBLE at 100 and 200 labels, ``contribution`` at 100 and 50, its random-marks control, and true-reward
SAC as the ceiling). The tasks, seeds and conditions are the sweep's; the conditions are
``recipes/rl_condition/*.yaml``. Each run is ``python recipes/sac_annopref.py +sweeps=P +rl_condition=C
env.name=T seed=S resume=auto``, in ``runs/P/T/C/seedS``, with this checkout's library; a run that was stopped
continues from its checkpoint. The cells go seed-major (every task and condition of seed 0, then seed 1, ...),
so a grid stopped part-way is balanced. As each run ends, one row is appended to ``--csv``
(``docs/results/P.csv``): task, condition, labels, seed, ``final_score`` (the mean ``eval/score``, true return /
1000, of the last ``--last-k`` evaluations), ``auc`` (the mean over all evaluations), the learned reward's
quality on the agent's own data at the evaluations (``pearson``, ``spearman``, ``accuracy``, each as
``_final``, the mean of the last ``--last-k``, and ``_mean``, over all; empty for ``sac``), the steps, the run's
wall minutes and its directory; its evaluations go to ``P_evals.csv`` beside it, so the curves need no run
directories. Cells already in the CSV are not run again, so an unfinished grid continues where it stopped.

``--report`` writes ``P.md`` beside the CSV: final score and AUC per condition and task with 95% bootstrap
intervals over seeds (stratified by task when pooled), each condition as a share of true-reward SAC, the
reward-quality measures, every comparison paired by seed with its bootstrap and t intervals, the paired SD,
the smallest difference the seeds detect with 80% power and the paired win rate, the unpaired P(improvement)
in its own table, label efficiency (final score) and the label exchange rate (reward quality), the spread
between seeds on each ruler, the grid's run time, and ``P_curves.png`` (``recipes/figures.py``'s curves of the
evaluations CSV).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

from recipes.rl_grid import (
    CONDITIONS,
    EVAL_FIELDS,
    PROTOCOLS,
    RECIPES,
    ROOT,
    append_rows,
    eval_rows,
    evals_path,
    read_evals,
    read_rows,
    record_run,
    row_of,
    run_dir,
    sweep_grid,
)
from recipes.rl_report import plot_benchmark_curves, write_report
from recipes.runs import AnalysisError, load_run


def run_cell(
    runs: Path, protocol: str, task: str, condition: str, seed: int, extra: list[str]
) -> tuple[int, float, Path]:
    """Runs (or continues) one cell of ``protocol`` as its own process; returns (exit code, minutes, log file)."""
    log = runs / "logs" / f"{task}_{condition}_seed{seed}.log"
    command = [
        sys.executable,
        str(RECIPES / "sac_annopref.py"),
        f"+sweeps={protocol}",
        f"+rl_condition={condition}",
        f"env.name={task}",
        f"seed={seed}",
        "resume=auto",
        f"run_dir={run_dir(runs, task, condition, seed)}",
        *extra,
    ]
    # The library of this checkout, not whichever one the interpreter has installed (a grid run from a fixed clone).
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    start = time.time()
    with log.open("w") as f:
        code = subprocess.run(command, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT).returncode
    return code, (time.time() - start) / 60, log


def run_grid(args) -> None:
    """Runs the cells missing from ``args.csv``, seed-major (every condition and task of seed 0, then seed 1, ...),
    so a grid stopped part-way has the same seeds in every cell; each run's rows are appended as it ends."""
    tasks, conditions, seeds = sweep_grid(args.protocol)
    tasks, seeds = args.tasks or tasks, list(range(args.seeds)) if args.seeds else seeds
    conditions = args.conditions or conditions
    done = {(r["task"], r["condition"], r["seed"]) for r in read_rows(args.csv)}
    todo = [(t, c, s) for s in seeds for t in tasks for c in conditions if (t, c, s) not in done]
    print(f"{len(todo)} runs to go ({len(done)} in {args.csv})", flush=True)
    (args.runs / "logs").mkdir(parents=True, exist_ok=True)
    start = time.time()
    with ThreadPoolExecutor(args.workers) as pool:  # each run is its own process, one torch thread
        futures = {pool.submit(run_cell, args.runs, args.protocol, *cell, args.overrides): cell for cell in todo}
        for i, future in enumerate(as_completed(futures), 1):
            task, condition, seed = futures[future]
            code, minutes, log = future.result()
            prefix = f"[{i}/{len(todo)} {(time.time() - start) / 60:5.1f} min] {task} {condition} seed {seed}"
            if code != 0:
                print(f"{prefix}: failed (exit {code}), see {log}", flush=True)
                continue
            row = record_run(
                args.csv, load_run(run_dir(args.runs, task, condition, seed)), condition, args.last_k, minutes
            )
            print(
                f"{prefix}: final score {row['final_score']:.3f}, AUC {row['auc']:.3f} ({minutes:.1f} min)", flush=True
            )


def collect(args) -> None:
    """Rows and curves for the finished runs under ``args.collect`` (a sweep's ``runs/rl_benchmark``) that
    the CSVs lack; a run with a row but no curve (a grid from before the curves CSV) gets its curve."""
    done = {(r["task"], r["condition"], r["seed"]) for r in read_rows(args.csv)}
    curves = {(r.task, r.method, r.seed) for r in read_evals(args.csv)}
    for config in sorted(Path(args.collect).glob("*/*/seed*/config.yaml")):
        directory = config.parent
        condition = directory.parent.name
        try:
            run = load_run(directory)
            row = row_of(run, condition, args.last_k)
        except AnalysisError as err:
            print(f"skipped: {err}")
            continue
        cell = (row["task"], condition, row["seed"])
        if cell not in done:
            record_run(args.csv, run, condition, args.last_k)
            print(f"added {directory}")
        elif cell not in curves:
            append_rows(evals_path(args.csv), eval_rows(run, condition), EVAL_FIELDS)
            print(f"added the curve of {directory}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", type=int, default=2, help="runs at a time (one torch thread each). Default 2")
    parser.add_argument("--tasks", nargs="+", help="override the sweep's tasks")
    parser.add_argument("--seeds", type=int, help="override the sweep's seed count")
    parser.add_argument(
        "--protocol",
        choices=PROTOCOLS,
        default="rl_benchmark",
        help="the sweep (sweeps/<protocol>.yaml), and the default --csv and --runs. Default rl_benchmark",
    )
    parser.add_argument("--conditions", nargs="+", choices=CONDITIONS, help="override the sweep's conditions")
    parser.add_argument("--csv", type=Path, help="the results CSV. Default docs/results/<protocol>.csv")
    parser.add_argument("--runs", type=Path, help="where the runs are made. Default runs/<protocol>")
    parser.add_argument(
        "--last-k", type=int, default=5, help="evaluations in the final score. Default 5 (the last 10k steps)"
    )
    parser.add_argument("--collect", type=Path, help="add the finished runs under this directory to the CSV")
    parser.add_argument("--report", action="store_true", help="write rl_benchmark.md beside the CSV")
    parser.add_argument(
        "overrides", nargs="*", help="config overrides for every run, after `--` (e.g. -- collector.total_frames=2000)"
    )
    args = parser.parse_args(argv)
    args.csv = args.csv or ROOT / "docs" / "results" / f"{args.protocol}.csv"
    args.runs = args.runs or ROOT / "runs" / args.protocol
    if args.collect:
        collect(args)
    elif args.report:
        plot_benchmark_curves(args.csv)
        print(write_report(read_rows(args.csv), args.csv, args.last_k, args.protocol))
    else:
        run_grid(args)


if __name__ == "__main__":
    main()
