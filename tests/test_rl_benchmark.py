"""recipes/rl_benchmark.py: the grid's configs, a run's row, a grid that continues, the report's statistics."""

from __future__ import annotations

import csv
import warnings
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf
from scipy import stats

from recipes import rl_benchmark as rlb
from recipes import rl_comparisons, rl_grid, rl_report
from recipes.config_schema import validate_config
from recipes.metrics import CSV_FIELDS
from recipes.runs import AnalysisError, find_runs, load_run
from test_config_schema import compose_recipe
from torchrl_annopref.evaluation import exchange_rate, minimal_detectable_difference

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def test_the_grid_is_two_tasks_six_conditions_five_seeds_of_50k_steps():
    tasks, conditions, seeds = rl_grid.sweep_grid()
    assert tasks == ["walker-walk", "cheetah-run"] and seeds == [0, 1, 2, 3, 4]
    assert conditions == [
        "pebble",
        "contribution",
        "contribution_50labels",
        "contribution_random",
        "contribution_standardized",
        "paper",
    ]
    assert rl_grid.CONDITIONS == [
        "contribution",
        "contribution_50labels",
        "contribution_fpb10",
        "contribution_random",
        "contribution_standardized",
        "paper",
        "pebble",
        "pebble_200labels",
        "sac",
    ]
    tasks, conditions, seeds = rl_grid.sweep_grid("rl_benchmark_spread")  # the same tasks and seeds, its own conditions
    assert tasks == ["walker-walk", "cheetah-run"] and seeds == [0, 1, 2, 3, 4]
    assert conditions == [
        "pebble",
        "contribution",
        "contribution_random",
        "contribution_50labels",
        "pebble_200labels",
        "sac",
    ]
    with pytest.raises(ValueError, match="protocol must be one of"):
        rl_grid.sweep_grid("rl_benchmark_other")


@pytest.mark.parametrize(
    "condition, method, labels, per_round",
    [
        ("pebble", "pebble", 100, 10),
        ("contribution", "annopref", 100, 10),
        ("contribution_random", "annopref", 100, 10),
        ("contribution_50labels", "annopref", 50, 5),
        ("pebble_200labels", "pebble", 200, 20),
        ("sac", "sac", 100, 10),
        ("contribution_fpb10", "annopref", 100, 10),
    ],
)
def test_the_spread_protocol_gives_every_budget_ten_rounds_5000_steps_apart(
    condition, method, labels, per_round, tmp_path
):
    cfg = compose_recipe("+sweeps=rl_benchmark_spread", f"+rl_condition={condition}", "seed=3", "env.name=cheetah-run")
    assert OmegaConf.to_container(cfg)["run_dir"].startswith("runs/${sweep_name}/")
    cfg.run_dir = str(tmp_path)
    validate_config(cfg)
    for key, value in {
        "method": method,
        "feedback.max": labels,
        "feedback.per_round": per_round,
        "feedback.every": 5000,
        "collector.total_frames": 50000,
        "env.frame_skip": 4,
        "env.seed": 1003,
        "env.eval_seed": 2003,
        "sweep_name": "rl_benchmark_spread",
        "eval.every": 2000,
        "eval.reward_quality.transitions": 10000,
        "network.num_cells": [256, 256],
        "reward.explanation": "contribution",
        "collector.frames_per_batch": 10 if condition == "contribution_fpb10" else 1,
        "optim.utd_ratio": 1.0,
    }.items():
        assert OmegaConf.select(cfg, key) == value, key
    start = cfg.collector.init_random_frames + cfg.collector.unsup_frames
    rounds = [start + i * cfg.feedback.every for i in range(-(-labels // per_round))]
    assert len(rounds) == 10 and rounds[-1] == 47000 < cfg.collector.total_frames  # every label asked before the end
    assert all(r % 250 == 0 for r in rounds)  # at episode ends (250 agent steps), so no round waits
    # the old protocol keeps its schedule
    old = compose_recipe("+sweeps=rl_benchmark", "+rl_condition=contribution_50labels")
    assert (old.feedback.every, old.feedback.per_round, old.feedback.max) == (1500, 20, 50)


@pytest.mark.parametrize(
    "condition, expected",
    [
        ("pebble", {"method": "pebble", "feedback.max": 100}),
        (
            "contribution",
            {
                "method": "annopref",
                "reward.explanation": "contribution",
                "reward.structural_coef": 0.0,
                "feedback.max": 100,
                "feedback.oracle": "auto",
                "reward.standardize": False,
            },
        ),
        ("contribution_50labels", {"method": "annopref", "reward.explanation": "contribution", "feedback.max": 50}),
        (
            "contribution_random",
            {"method": "annopref", "reward.explanation": "contribution", "feedback.oracle": "random"},
        ),
        (
            "contribution_standardized",
            {
                "method": "annopref",
                "reward.explanation": "contribution",
                "reward.standardize": True,
                "feedback.max": 100,
            },
        ),
        ("paper", {"method": "annopref", "reward.explanation": "saliency", "reward.structural_coef": 0.1}),
    ],
)
def test_each_condition_is_the_quick_preset_at_50k_steps_with_its_own_changes(condition, expected, tmp_path):
    cfg = compose_recipe("+sweeps=rl_benchmark", f"+rl_condition={condition}", "seed=3", "env.name=cheetah-run")
    # the run directory names the cell (hydra resolves it inside a job; here, its pattern)
    assert OmegaConf.to_container(cfg)["run_dir"].endswith(
        "/${env.name}/${hydra:runtime.choices.rl_condition}/seed${seed}"
    )
    cfg.run_dir = str(tmp_path)
    validate_config(cfg)
    for key, value in {
        **expected,
        "collector.total_frames": 50000,
        "env.frame_skip": 4,
        "feedback.teacher": "oracle",
        "env.seed": 1003,
        "env.eval_seed": 2003,
        "network.num_cells": [256, 256],
    }.items():
        assert OmegaConf.select(cfg, key) == value, key


def test_the_cluster_sweep_is_the_same_grid_and_names_each_cell_its_run_dir():
    from hydra import compose, initialize_config_dir
    from hydra.core.hydra_config import HydraConfig

    from test_analyze import sweep_points

    jobs, _ = sweep_points("rl_benchmark")
    tasks, conditions, seeds = rl_grid.sweep_grid()
    cells = {tuple(sorted(job)) for job in jobs}
    assert cells == {
        tuple(sorted([f"env.name={t}", f"+rl_condition={c}", f"seed={s}"]))
        for t in tasks
        for c in conditions
        for s in seeds
    }
    spread_jobs, _ = sweep_points("rl_benchmark_spread")
    tasks, conditions, seeds = rl_grid.sweep_grid("rl_benchmark_spread")
    assert {tuple(sorted(job)) for job in spread_jobs} == {
        tuple(sorted([f"env.name={t}", f"+rl_condition={c}", f"seed={s}"]))
        for t in tasks
        for c in conditions
        for s in seeds
    }
    with initialize_config_dir(config_dir=str(RECIPES), version_base="1.3"):
        try:
            for job in (jobs[0], jobs[-1]):
                cfg = compose("config", overrides=["+sweeps=rl_benchmark", *job], return_hydra_config=True)
                HydraConfig.instance().set_config(cfg)  # what a hydra job has, for ${hydra:...}
                point = dict(override.lstrip("+").split("=") for override in job)
                expected = f"runs/rl_benchmark/{point['env.name']}/{point['rl_condition']}/seed{point['seed']}"
                assert cfg.run_dir == f"{cfg.hydra.sweep.dir}/{cfg.hydra.sweep.subdir}" == expected
                assert rl_grid.run_dir(
                    Path("runs/rl_benchmark"), point["env.name"], point["rl_condition"], int(point["seed"])
                ) == Path(expected)
        finally:
            HydraConfig.instance().cfg = None


def write_run(
    directory: Path,
    task: str,
    condition_cfg: dict,
    seed: int,
    scores,
    *,
    total=500,
    alpha=0.01,
    labels=None,
    learned=True,
) -> Path:
    """A finished run as the recipe leaves it: evaluations every 100 steps with ``scores``, the learned
    return 100 × score (unless not ``learned``, as `sac`), SAC's ``alpha`` and, if given, the ``labels``."""
    directory.mkdir(parents=True)
    cfg = {
        "method": "annopref",
        "seed": seed,
        "env": {"name": task, "frame_skip": 4},
        "collector": {"total_frames": total},
        "feedback": {"teacher": "oracle", "max": 100},
        **condition_cfg,
    }
    OmegaConf.save(OmegaConf.create(cfg), directory / "config.yaml")
    with (directory / "metrics.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, CSV_FIELDS)
        writer.writeheader()
        writer.writerows(
            {
                "step": 100 * (i + 1),
                "eval/score": s,
                **({"eval/learned_return": 100 * s} if learned else {}),
                "alpha": alpha,
                **({"feedback/labels": labels[i]} if labels else {}),
            }
            for i, s in enumerate(scores)
        )
    return directory


def test_a_runs_row_has_its_final_score_and_auc(tmp_path):
    directory = write_run(
        tmp_path / "walker-walk" / "contribution" / "seed2", "walker-walk", {}, 2, [0.1, 0.2, 0.3, 0.4, 0.6]
    )
    row = rl_grid.row_of(load_run(directory), "contribution", last_k=2, minutes=3.25)
    assert row == {
        "task": "walker-walk",
        "condition": "contribution",
        "labels": 100,
        "seed": 2,
        "final_score": pytest.approx(0.5),
        "auc": pytest.approx(0.32),
        "steps": 500,
        "minutes": 3.2,
        "run_dir": str(directory),
        **{field: "" for field in rl_grid.QUALITY_FIELDS},
    }  # none logged
    unfinished = write_run(tmp_path / "other", "walker-walk", {}, 0, [0.1], total=1000)
    with pytest.raises(AnalysisError, match="not finished \\(step 100 of 1000\\)"):
        rl_grid.row_of(load_run(unfinished), "contribution", last_k=2)


def test_the_grid_runs_only_the_cells_the_csv_lacks_and_writes_a_row_as_each_run_ends(tmp_path, monkeypatch):
    made = []

    def fake_run_cell(runs, protocol, task, condition, seed, extra):
        assert protocol == "rl_benchmark"
        made.append((task, condition, seed))
        if condition == "paper":
            return 1, 0.5, runs / "logs" / "x.log"  # a failed run: no row
        write_run(rl_grid.run_dir(runs, task, condition, seed), task, {}, seed, [0.1, 0.3], total=200)
        return 0, 1.0, runs / "logs" / "x.log"

    monkeypatch.setattr(rlb, "run_cell", fake_run_cell)
    monkeypatch.setattr(rlb, "sweep_grid", lambda protocol: (["walker-walk", "cheetah-run"], ["pebble"], [0, 1]))
    results = tmp_path / "rl.csv"
    args = ["--csv", str(results), "--runs", str(tmp_path / "runs"), "--workers", "1", "--last-k", "1"]
    rlb.main([*args, "--conditions", "pebble", "paper", "--seeds", "1"])
    assert sorted(made) == [
        ("cheetah-run", "paper", 0),
        ("cheetah-run", "pebble", 0),
        ("walker-walk", "paper", 0),
        ("walker-walk", "pebble", 0),
    ]
    made.clear()
    rlb.main([*args, "--conditions", "pebble", "paper"])  # both seeds now: seed 0's PEBBLE runs are in the CSV
    assert sorted(made) == [
        ("cheetah-run", "paper", 0),
        ("cheetah-run", "paper", 1),
        ("cheetah-run", "pebble", 1),
        ("walker-walk", "paper", 0),
        ("walker-walk", "paper", 1),
        ("walker-walk", "pebble", 1),
    ]
    rows = rl_grid.read_rows(results)
    assert sorted((r["task"], r["seed"]) for r in rows) == [
        ("cheetah-run", 0),
        ("cheetah-run", 1),
        ("walker-walk", 0),
        ("walker-walk", 1),
    ]
    assert {r["condition"] for r in rows} == {"pebble"} and all(r["final_score"] == pytest.approx(0.3) for r in rows)
    curves = rl_grid.read_evals(results)  # each finished run's evaluations, beside its row
    assert sorted((r.task, r.method, r.seed) for r in curves) == sorted((r["task"], "pebble", r["seed"]) for r in rows)
    assert all(r.steps.tolist() == [100, 200] and r.scores.tolist() == [0.1, 0.3] for r in curves)


def test_collect_adds_the_finished_runs_of_a_sweep_once(tmp_path):
    root = tmp_path / "runs"
    write_run(root / "walker-walk" / "pebble" / "seed0", "walker-walk", {"method": "pebble"}, 0, [0.2, 0.4], total=200)
    write_run(
        root / "walker-walk" / "contribution_50labels" / "seed1",
        "walker-walk",
        {"feedback": {"teacher": "oracle", "max": 50}},
        1,
        [0.3],
        total=100,
    )
    write_run(root / "cheetah-run" / "paper" / "seed0", "cheetah-run", {}, 0, [0.1], total=1000)  # unfinished
    results = tmp_path / "rl.csv"
    for _ in range(2):
        rlb.main(["--csv", str(results), "--collect", str(root), "--last-k", "1"])
    rows = rl_grid.read_rows(results)
    assert [(r["condition"], r["labels"], r["seed"], r["final_score"], r["auc"]) for r in rows] == [
        ("contribution_50labels", 50, 1, 0.3, 0.3),
        ("pebble", 100, 0, 0.4, pytest.approx(0.3)),
    ]
    curves = {(r.method, r.seed): r for r in rl_grid.read_evals(results)}
    assert sorted(curves) == [("contribution_50labels", 1), ("pebble", 0)]
    assert curves[("pebble", 0)].scores.tolist() == [0.2, 0.4] and curves[("pebble", 0)].steps.tolist() == [100, 200]


def test_collect_gives_a_run_with_a_row_but_no_curve_its_curve(tmp_path):
    root, results = tmp_path / "runs", tmp_path / "rl.csv"
    directory = write_run(
        root / "walker-walk" / "pebble" / "seed0", "walker-walk", {"method": "pebble"}, 0, [0.2, 0.4], total=200
    )
    rl_grid.append_rows(
        results, [rl_grid.row_of(load_run(directory), "pebble", last_k=1)], rl_grid.FIELDS
    )  # a row from before the curves
    rlb.main(["--csv", str(results), "--collect", str(root), "--last-k", "1"])
    assert len(rl_grid.read_rows(results)) == 1
    ((method, scores, alpha),) = [
        (r.method, r.scores.tolist(), r.extras["alpha"].tolist()) for r in rl_grid.read_evals(results)
    ]
    assert (method, scores, alpha) == ("pebble", [0.2, 0.4], [0.01, 0.01])


def test_a_run_killed_between_its_curve_and_its_row_is_recorded_once(tmp_path):
    directory = write_run(tmp_path / "run", "walker-walk", {}, 0, [0.2, 0.4], total=200)
    results = tmp_path / "rl.csv"
    rl_grid.append_rows(
        rl_grid.evals_path(results), rl_grid.eval_rows(load_run(directory), "pebble"), rl_grid.EVAL_FIELDS
    )  # then killed
    assert rl_grid.read_rows(results) == []
    rl_grid.record_run(
        results, load_run(directory), "pebble", last_k=1
    )  # the next grid finds the cell missing and records it
    rl_grid.record_run(
        results, load_run(directory), "pebble", last_k=1
    )  # and, were it recorded twice, still one row and curve
    assert [(r["condition"], r["final_score"]) for r in rl_grid.read_rows(results)] == [("pebble", 0.4)]
    (curve,) = rl_grid.read_evals(results)
    assert curve.steps.tolist() == [100, 200] and curve.scores.tolist() == [0.2, 0.4]


def test_a_csv_with_other_columns_is_refused_and_kept(tmp_path):
    evals = tmp_path / "rl_evals.csv"
    evals.write_text("task,condition,seed,step,labels,score\nwalker-walk,pebble,0,100,0,0.1\n")  # an older version's
    directory = write_run(tmp_path / "run", "walker-walk", {}, 0, [0.2], total=100)
    with pytest.raises(
        ValueError,
        match="rl_evals.csv: its columns are task,condition,seed,step,labels,score, this "
        "version writes .*learned_return,alpha,pearson,spearman,accuracy; move it aside",
    ):
        rl_grid.record_run(tmp_path / "rl.csv", load_run(directory), "pebble", last_k=1)
    assert evals.read_text().endswith("0.1\n") and not (tmp_path / "rl.csv").exists()  # nothing written


def test_a_curve_without_the_extra_columns_reads_as_nan(tmp_path):
    directory = tmp_path / "run"
    directory.mkdir()
    OmegaConf.save(
        OmegaConf.create(
            {
                "method": "pebble",
                "seed": 0,
                "env": {"name": "walker-walk"},
                "collector": {"total_frames": 100},
                "feedback": {"teacher": "oracle", "max": 100},
            }
        ),
        directory / "config.yaml",
    )
    (directory / "metrics.csv").write_text("step,eval/score\n100,0.3\n")  # no learned return, no alpha logged
    rl_grid.record_run(tmp_path / "rl.csv", load_run(directory), "pebble", last_k=1)
    assert rl_grid.evals_path(tmp_path / "rl.csv").read_text().splitlines()[1] == "walker-walk,pebble,0,100,0,0.3,,,,,"
    (curve,) = rl_grid.read_evals(tmp_path / "rl.csv")
    assert all(np.isnan(values).all() for values in curve.extras.values()) and len(curve.extras) == 5
    # an evals CSV from before the reward-quality columns (the first protocol's) reads them as NaN
    old = tmp_path / "old.csv"
    rl_grid.evals_path(old).write_text(
        "task,condition,seed,step,labels,score,learned_return,alpha\nwalker-walk,pebble,0,100,0,0.3,30.0,0.01\n"
    )
    (curve,) = rl_grid.read_evals(old)
    assert curve.extras["alpha"].tolist() == [0.01] and np.isnan(curve.extras["reward_quality/pearson"]).all()


def test_the_report_scores_the_curves_with_its_own_last_k(tmp_path):
    results = tmp_path / "rl.csv"
    for condition in ("pebble", "contribution"):
        directory = write_run(tmp_path / condition, "walker-walk", {}, 0, [0.1, 0.2, 0.6], total=300)
        rl_grid.record_run(results, load_run(directory), condition, last_k=1)  # recorded with the last evaluation only
    text = rl_report.write_report(rl_grid.read_rows(results), results, last_k=2)
    assert "| pebble | 100 | 0.400 (1 seed) | 0.400 (1 seed) |" in text  # (0.2 + 0.6) / 2, not the row's 0.6
    assert "| pebble | 100 | 0.300 (1 seed) |" in text  # AUC over all three
    with pytest.raises(ValueError, match="last_k must be a positive int, got 0"):
        rl_report.write_report(rl_grid.read_rows(results), results, last_k=0)


def test_label_efficiency_finds_the_smallest_budget_whose_paired_interval_reaches_zero(tmp_path):
    rows = []
    for s in range(4):
        rows.append(
            {"task": "walker-walk", "condition": "pebble", "labels": 100, "seed": s, "final_score": 0.3, "auc": 0}
        )
        # 50 labels: 0.1 below PEBBLE on every seed (interval [-0.1, -0.1]); 100 labels: -0.05 .. +0.1
        rows.append(
            {
                "task": "walker-walk",
                "condition": "contribution_50labels",
                "labels": 50,
                "seed": s,
                "final_score": 0.2,
                "auc": 0,
            }
        )
        rows.append(
            {
                "task": "walker-walk",
                "condition": "contribution",
                "labels": 100,
                "seed": s,
                "final_score": 0.25 + 0.05 * s,
                "auc": 0,
            }
        )

    def report(keep) -> str:
        return rl_report.write_report([r for r in rows if keep(r)], tmp_path / "rl.csv", last_k=5)

    text = report(lambda r: True)
    assert "| 50 | contribution_50labels | -0.100 [-0.100, -0.100] below | -0.100 [-0.100, -0.100] below |" in text
    line = next(x for x in text.splitlines() if x.startswith("| 100 | contribution |"))
    assert line.count(" matches") == 2 and line.split("|")[3].strip().startswith("0.025 [")
    assert "Smallest budget that matches pebble's 100 labels: walker-walk: 100, both tasks: 100." in text
    assert "walker-walk: none of 50, both tasks: none of 50." in report(lambda r: r["condition"] != "contribution")
    # contribution on two seeds: an interval of the two differences [-0.05, 0], which would "match"; not judged
    two = report(lambda r: r["seed"] < (2 if r["condition"] == "contribution" else 3))
    assert "| 100 | contribution | -0.025 [-0.050, 0.000] |" in two
    assert "walker-walk: none of 50 (100 not judged yet)" in two
    assert "walker-walk: not judged yet" in report(lambda r: r["seed"] == 0)
    assert rl_comparisons._smallest_match({50: None, 100: "matches"}) == "100 (50 not judged yet)"


def test_the_report_draws_the_curves_from_the_curves_csv_and_states_the_run_time(tmp_path):
    root, results = tmp_path / "runs", tmp_path / "rl.csv"
    for condition, seed, minutes, labels in (
        ("pebble", 0, 10.0, [20, 40]),
        ("pebble", 1, 14.0, [40, 40]),
        ("contribution", 0, 12.0, None),
    ):
        directory = write_run(
            root / "walker-walk" / condition / f"seed{seed}",
            "walker-walk",
            {},
            seed,
            [0.1, 0.2],
            total=200,
            alpha=0.01 * (seed + 1),
            labels=labels,
        )
        rl_grid.record_run(results, load_run(directory), condition, last_k=1, minutes=minutes)
    assert rlb.main(["--csv", str(results), "--report"]) is None
    assert (tmp_path / "rl_curves.png").stat().st_size > 0
    text = (tmp_path / "rl.md").read_text()
    assert "![mean eval score over seeds against agent steps](rl_curves.png)" in text
    assert (
        "3 runs timed: 0.6 h of run time in all, median 12.0 min a run (10.0-14.0; a resumed run counts its last "
        "process only). At that median the sweep's 60 runs take 6.0 h two at a time"
    ) in text
    # every run's evaluations are 0.1, 0.2 (both within the last 5); the two pebble seeds' final scores are equal
    within, between = np.std([0.1, 0.2], ddof=1) / np.sqrt(2), 0.0
    # true return 1000 x mean score, learned return 100 x mean score, alpha: pebble seeds 0.01 and 0.02
    # all labels by: seed 0 had its 40 at step 200, seed 1 at 100; a run with no label logged (as `sac`) has none
    assert "| walker-walk | pebble | 2 | 150 | 15.0 | 0.0150 | 200 |" in text
    assert "| walker-walk | contribution | 1 | 150 | 15.0 | 0.0100 | — |" in text
    assert (
        f"policy's drift together; mean over 3 runs): {within:.3f}. Between seeds (std of the final scores of one "
        f"task and condition, mean over 1 cell): {between:.3f}."
    ) in text


def test_the_reward_sac_saw_has_no_learned_return_or_labels_for_true_reward_sac(tmp_path):
    results = tmp_path / "rl.csv"
    for condition, learned in (("pebble", True), ("sac", False)):
        directory = write_run(
            tmp_path / condition,
            "walker-walk",
            {},
            0,
            [0.1, 0.3],
            total=200,
            labels=[40, 40] if learned else None,
            learned=learned,
        )
        rl_grid.record_run(results, load_run(directory), condition, last_k=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "Mean of empty slice" from sac's all-NaN learned return
        text = rl_report.write_report(rl_grid.read_rows(results), results, last_k=2)
    assert "| walker-walk | pebble | 1 | 200 | 20.0 | 0.0100 | 100 |" in text
    assert "| walker-walk | sac | 1 | 200 | — | 0.0100 | — |" in text


def test_the_report_pairs_by_seed_and_its_intervals_and_p_improvement_are_right(tmp_path):
    rng = np.random.default_rng(0)
    base = {t: rng.uniform(0.1, 0.5, 6) for t in ("cheetah-run", "walker-walk")}
    gain = {"cheetah-run": 0.1, "walker-walk": -0.02}
    rows = []
    for t in base:
        for s in range(6):
            rows.append(
                {"task": t, "condition": "pebble", "labels": 100, "seed": s, "final_score": base[t][s], "auc": 0.1}
            )
            rows.append(
                {
                    "task": t,
                    "condition": "contribution",
                    "labels": 100,
                    "seed": s,
                    "final_score": base[t][s] + gain[t] + 0.01 * s,
                    "auc": 0.2,
                }
            )
    text = rl_report.write_report(rows, tmp_path / "rl.csv", last_k=5)
    assert (tmp_path / "rl.md").read_text() == text

    def paired_row(ruler: str, scope: str) -> list[str]:
        line = next(x for x in text.splitlines() if x.startswith(f"| contribution − pebble | {ruler} | {scope} |"))
        return [c.strip().strip("*") for c in line.split("|")[1:-1]]

    a = np.array(
        [[r["final_score"] for r in rows if r["task"] == t and r["condition"] == "contribution"] for t in base]
    ).T
    b = np.array([[r["final_score"] for r in rows if r["task"] == t and r["condition"] == "pebble"] for t in base]).T
    # cheetah-run: differences 0.1 + 0.01 s, s = 0..5, mean 0.125; walker-walk: -0.02 + 0.01 s, mean 0.005
    cells = paired_row("final score", "cheetah-run")
    assert cells[3:5] == ["6", "+0.125"]
    low, high = (float(x) for x in cells[5].strip("[]").split(","))
    assert 0.1 <= low < 0.125 < high <= 0.15  # the bootstrap: within the range of the six differences
    d = a[:, 0] - b[:, 0]
    t = stats.ttest_1samp(d, 0).confidence_interval(0.95)
    assert cells[6] == f"[{t.low:+.3f}, {t.high:+.3f}]" and cells[7] == f"{d.std(ddof=1):.3f}"
    assert cells[8] == f"{minimal_detectable_difference(d.std(ddof=1), 6):.3f}"
    assert cells[9] == "1.00"  # every seed ahead of its pair
    both = paired_row("final score", "both")
    assert both[4] == "+0.065" and both[7] == f"{np.sqrt(((a - b).var(0, ddof=1)).mean()):.3f}"
    assert (
        paired_row("final score", "walker-walk")[9] == f"{(3 + 0.5) / 6:.2f}"
    )  # seeds 3-5 ahead, seed 2 ties: one half
    # the unpaired probability of improvement, in its own table
    line = next(
        x
        for x in text.split("## P(improvement), unpaired")[1].splitlines()
        if x.startswith("| contribution − pebble | final score |")
    )
    per_task = [np.mean([[(x > y) + 0.5 * (x == y) for y in b[:, j]] for x in a[:, j]]) for j in range(2)]
    assert line == (
        f"| contribution − pebble | final score | {per_task[0]:.2f} | {per_task[1]:.2f} | {np.mean(per_task):.2f} |"
    )
    assert (
        "P(improvement)"
        not in text.split("## Paired differences (by seed)")[1]
        .split("## P(improvement)")[0]
        .split("the paired counterpart of P(improvement)")[1]
    )  # the paired table has no unpaired column
    assert paired_row("AUC", "cheetah-run")[4:8] == ["+0.100", "[+0.100, +0.100]", "[+0.100, +0.100]", "0.000"]


def test_with_one_seed_the_report_gives_the_values_and_no_interval(tmp_path):
    rows = [
        {"task": "walker-walk", "condition": c, "labels": 100, "seed": 0, "final_score": v, "auc": v / 2}
        for c, v in (("pebble", 0.179), ("contribution", 0.285))
    ]
    rows.append({**rows[0], "seed": 1, "condition": "pebble"})  # a second pebble seed with no pair
    text = rl_report.write_report(rows, tmp_path / "rl.csv", last_k=5)
    assert "| contribution | 100 | 0.285 (1 seed) | 0.285 (1 seed) |" in text
    assert "| pebble | 100 | 0.179 [0.179, 0.179] |" in text  # two seeds, both 0.179: an interval
    assert "| contribution − pebble | final score | walker-walk | 1 | +0.106 | | | | | 1.00 |" in text


def test_analyze_names_a_methods_budgets_apart_when_they_differ(tmp_path):
    for condition, budget in (("contribution", 100), ("contribution_50labels", 50)):
        write_run(
            tmp_path / "walker-walk" / condition / "seed0",
            "walker-walk",
            {"reward": {"explanation": "contribution"}, "feedback": {"teacher": "oracle", "max": budget}},
            0,
            [0.2],
        )
    runs, _ = find_runs([tmp_path])
    assert sorted(r.method for r in runs) == ["annopref-contribution (100 labels)", "annopref-contribution (50 labels)"]


def test_a_pooled_cell_over_fewer_seeds_than_a_task_has_says_so(tmp_path):
    rows = [
        {"task": t, "condition": "pebble", "labels": 100, "seed": s, "final_score": 0.1 * (s + 1), "auc": 0.1}
        for t, seeds in (("walker-walk", 3), ("cheetah-run", 2))
        for s in range(seeds)
    ]
    text = rl_report.write_report(rows, tmp_path / "rl.csv", last_k=5)
    line = next(x for x in text.splitlines() if x.startswith("| pebble | 100 |"))
    # both tasks: seeds 0 and 1 of each, mean 0.15, while walker-walk's own cell has its three seeds (0.2)
    assert line.split("|")[4].strip().startswith("0.200 [") and line.split("|")[5].strip().startswith("0.150 [")
    assert line.endswith("(2 seeds per task) |")
    assert (
        "| pebble | 100 | 0.100 [0.100, 0.100] | 0.100 [0.100, 0.100] | 0.100 [0.100, 0.100] (2 seeds per task) |"
        in text
    )  # the AUC table: the same rule


def spread_rows(seeds=4) -> list[dict]:
    """The spread protocol's six conditions on two tasks: final scores and reward-quality measures with a per-seed
    wobble, and true-reward SAC without a learned reward (NaN quality)."""
    level = {
        "pebble": (0.2, 0.5),
        "pebble_200labels": (0.25, 0.6),
        "contribution": (0.3, 0.7),
        "contribution_50labels": (0.22, 0.55),
        "contribution_random": (0.24, 0.5),
        "sac": (0.5, np.nan),
    }
    labels = {
        "pebble": 100,
        "pebble_200labels": 200,
        "contribution": 100,
        "contribution_50labels": 50,
        "contribution_random": 100,
        "sac": 0,
    }
    rows = []
    for t, shift in (("walker-walk", 0.0), ("cheetah-run", 0.1)):
        for c, (score, quality) in level.items():
            for s in range(seeds):
                wobble = 0.01 * ((s * 7 + len(c)) % 5 - 2)
                q = {f"{m}_{k}": quality + wobble + shift for m in rl_grid.QUALITY for k in ("final", "mean")}
                rows.append(
                    {
                        "task": t,
                        "condition": c,
                        "labels": labels[c],
                        "seed": s,
                        "final_score": score + shift + wobble,
                        "auc": score,
                        **q,
                    }
                )
    return rows


def test_the_spread_report_gives_the_ceiling_share_the_reward_quality_and_the_exchange_rate(tmp_path):
    rows = spread_rows()
    text = rl_report.write_report(rows, tmp_path / "rl_benchmark_spread.csv", last_k=5, protocol="rl_benchmark_spread")
    assert text.startswith("# RL benchmark (rl_benchmark_spread)")

    def values(condition, task, metric="final_score"):
        return np.array([r[metric] for r in rows if r["condition"] == condition and r["task"] == task])

    # the share of SAC: the ratio of the means, both tasks the mean of the two shares
    share = {t: values("contribution", t).mean() / values("sac", t).mean() for t in ("cheetah-run", "walker-walk")}
    line = next(
        x for x in text.split("## Share of true-reward SAC")[1].splitlines() if x.startswith("| contribution |")
    )
    cells = [c.strip() for c in line.split("|")[1:-1]]
    assert [c.split(" ")[0] for c in cells[1:]] == [
        f"{share['cheetah-run']:.3f}",
        f"{share['walker-walk']:.3f}",
        f"{np.mean(list(share.values())):.3f}",
    ]
    assert "| sac |" not in text.split("## Share of true-reward SAC")[1].split("##")[0]
    # the reward's quality per condition; sac has none
    quality = text.split("### Pearson (final)")[1].split("###")[0]
    assert f"| contribution | 100 | {values('contribution', 'cheetah-run', 'pearson_final').mean():.3f} [" in quality
    assert "| sac |" not in quality
    # paired comparisons on the quality rulers too, never on sac's missing one
    gap = np.mean(
        [
            values("contribution", t, "pearson_final") - values("contribution_random", t, "pearson_final")
            for t in ("cheetah-run", "walker-walk")
        ]
    )
    assert f"| contribution − contribution_random | Pearson (final) | both | 4 | **{gap:+.3f}** |" in text
    # the exchange rate: PEBBLE's quality at 100 and 200 labels, interpolated in log2(labels)
    rates = text.split("## Label exchange rate on the reward's quality")[1].split("##")[0]
    for condition, labels in (("contribution", 100), ("contribution_50labels", 50)):
        line = next(x for x in rates.splitlines() if x.startswith(f"| Pearson (final) | {condition} | {labels} |"))
        cell = line.split("|")[4].strip()  # cheetah-run
        expected = exchange_rate(
            values(condition, "cheetah-run", "pearson_final")[:, None],
            values("pebble", "cheetah-run", "pearson_final")[:, None],
            values("pebble_200labels", "cheetah-run", "pearson_final")[:, None],
            marked_labels=labels,
            low_labels=100,
            high_labels=200,
        )
        assert cell.startswith(f"{expected:.2f} [")
    # the spread between seeds on each ruler, beside the return's
    spread = text.split("## Spread between seeds: the return and the reward's quality")[1].split("\n## ")[0]
    line = next(x for x in spread.splitlines() if x.startswith("| walker-walk | contribution | 4 |"))
    sd = f"{values('contribution', 'walker-walk').std(ddof=1):.3f}"
    assert line.split("|")[4].strip() == sd and line.split("|")[5].strip() == sd  # the same wobble on both rulers
    assert "| walker-walk | sac | 4 |" in spread  # its return's spread, no quality
    # the old protocol's report of the same rows has no exchange rate without pebble_200labels
    old = rl_report.write_report(
        [r for r in rows if r["condition"] != "pebble_200labels"], tmp_path / "rl.csv", last_k=5
    )
    assert "## Label exchange rate" not in old and "## Share of true-reward SAC" in old


def test_the_exchange_rate_is_not_read_where_pebbles_quality_does_not_rise(tmp_path):
    rows = [
        r if r["condition"] != "pebble_200labels" else {**r, **{f: r[f] - 0.2 for f in rl_grid.QUALITY_FIELDS}}
        for r in spread_rows()
    ]
    text = rl_report.write_report(rows, tmp_path / "rl.csv", last_k=5)
    rates = text.split("## Label exchange rate on the reward's quality")[1].split("##")[0]
    line = next(x for x in rates.splitlines() if x.startswith("| Pearson (final) | contribution | 100 |"))
    assert line.split("|")[4].strip().startswith("n/a [interval undefined: no rise in 100% of replicates]")
