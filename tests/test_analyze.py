"""recipes/analyze.py on synthetic runs with known aggregates, and the sweep configs in recipes/sweeps/."""

from __future__ import annotations

import csv
import functools
import itertools
from pathlib import Path

import numpy as np
import pytest
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from scipy.stats import trim_mean

from recipes import analyze, figures
from recipes.metrics import CSV_FIELDS
from recipes.runs import EVAL_EXTRAS, find_runs, load_run, method_label

RECIPES = Path(__file__).resolve().parents[1] / "recipes"

REPS = 200  # bootstrap replicates: enough to check the intervals' shape, fast
TASKS = ("walker-walk", "hopper-hop")
TEACHERS = ("oracle", "noisy")
METHODS = ("annopref", "pebble")
SEEDS = (0, 1, 2, 3)
TOTAL = 400  # steps of a finished synthetic run; evaluations at 100, 200, 300, 400


def final_value(task: str, teacher: str, method: str, seed: int) -> float:
    """The designed final score of a synthetic run (the mean of its last 3 evaluations)."""
    return 0.1 + 0.15 * TASKS.index(task) + 0.1 * TEACHERS.index(teacher) + 0.2 * (method == "annopref") + 0.05 * seed


def write_run(
    root: Path, task: str, teacher: str, method: str, seed: int, evals=None, *, total=TOTAL, rows=None
) -> Path:
    """A run directory as recipes/sac_annopref.py leaves it: config.yaml and metrics.csv.

    ``evals``: ``[(step, score)]``, by default four evaluations whose last three average to
    :func:`final_value`; between them, training rows without a score and a feedback round
    (10 labels) every 100 steps. ``rows`` replaces the rows altogether.
    """
    run_dir = root / task / teacher / method / f"seed{seed}"
    run_dir.mkdir(parents=True)
    cfg = {
        "method": method,
        "seed": seed,
        "run_dir": str(run_dir),
        "threads": 1,
        "env": {"name": task, "frame_skip": 1, "seed": 1000 + seed, "eval_seed": 2000 + seed, "score_max": 1000},
        "collector": {"total_frames": total},
        "feedback": {"teacher": teacher, "max": 40},
    }
    OmegaConf.save(OmegaConf.create(cfg), run_dir / "config.yaml")
    if rows is None:
        v = final_value(task, teacher, method, seed)
        evals = evals if evals is not None else [(100, 0.9), (200, v - 0.02), (300, v), (400, v + 0.02)]
        rows = []
        for step, score in evals:
            rows.append({"step": step - 50, "loss/actor": 1.0, "fps": 30.0})
            rows.append(
                {
                    "step": step,
                    "eval/score": score,
                    "eval/return": 1000 * score,
                    "feedback/labels": 10 * step // 100,
                    "feedback/rounds": step // 100,
                }
            )
    with (run_dir / "metrics.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, CSV_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    return run_dir


@pytest.fixture
def full_grid(tmp_path) -> Path:
    root = tmp_path / "runs"
    for point in itertools.product(TASKS, TEACHERS, METHODS, SEEDS):
        write_run(root, *point)
    return root


def expected_matrix(teacher: str, method: str, seeds=SEEDS, tasks=TASKS) -> np.ndarray:
    return np.array([[final_value(t, teacher, method, s) for t in tasks] for s in seeds])


def test_runs_are_found_and_grouped(full_grid):
    (full_grid / "walker-walk" / "oracle" / "annopref" / "seed0" / ".hydra").mkdir()  # hydra's own files: no run
    runs, problems = find_runs([full_grid])
    assert problems == []
    assert sorted(r.key for r in runs) == sorted(itertools.product(TASKS, TEACHERS, METHODS, SEEDS))
    run = next(r for r in runs if r.key == ("hopper-hop", "noisy", "pebble", 2))
    assert run.path.parts[-4:] == ("hopper-hop", "noisy", "pebble", "seed2")
    assert run.finished and run.last_step == TOTAL
    np.testing.assert_array_equal(run.steps, [100, 200, 300, 400])
    np.testing.assert_array_equal(run.labels, [10, 20, 30, 40])
    assert run.final_score(3) == pytest.approx(final_value(*run.key))
    assert run.final_score(None) == pytest.approx((0.9 + 3 * final_value(*run.key)) / 4)


def test_aggregates_match_an_independent_computation(full_grid, tmp_path):
    result = analyze.analyze([full_grid], tmp_path / "out", last_k=3, reps=REPS)
    for teacher, method in itertools.product(TEACHERS, METHODS):
        x = expected_matrix(teacher, method)  # [seeds, tasks]
        agg = result["aggregates"][(teacher, method)]
        assert (agg["tasks"], agg["runs"]) == (2, 4)
        assert agg["mean"][0] == pytest.approx(x.mean())
        assert agg["median"][0] == pytest.approx(np.median(x.mean(0)))
        assert agg["iqm"][0] == pytest.approx(trim_mean(x.ravel(), 0.25))
        assert agg["optimality_gap"][0] == pytest.approx(np.maximum(1 - x, 0).mean())
        for est, low, high in (agg[name] for name in ("mean", "median", "iqm", "optimality_gap")):
            assert low <= est + 1e-12 and est <= high + 1e-12
        assert x.min() <= agg["mean"][1] < agg["mean"][2] <= x.max()  # a resampled mean stays in the data's range
    # annopref's final scores are 0.2 above pebble's: P(annopref > pebble) by a pairwise count.
    for teacher in TEACHERS:
        a, b = expected_matrix(teacher, "annopref"), expected_matrix(teacher, "pebble")
        pairwise = np.mean(
            [[np.mean([(i > j) + 0.5 * (i == j) for i in a[:, t] for j in b[:, t]])] for t in range(len(TASKS))]
        )
        poi, tasks, runs_a, runs_b = result["improvement"][teacher]
        assert poi[0] == pytest.approx(pairwise) and (tasks, runs_a, runs_b) == (2, 4, 4)
    text = (tmp_path / "out" / "results.md").read_text()
    agg = result["aggregates"][("noisy", "annopref")]
    row = "| noisy | annopref | 2 | 4 | " + " | ".join(
        f"{e:.3f} [{lo:.3f}, {hi:.3f}]" for e, lo, hi in (agg[n] for n in ("mean", "median", "iqm", "optimality_gap"))
    )
    assert row in text
    assert f"{expected_matrix('oracle', 'pebble').mean():.3f}" in text
    assert "Nothing: every grid point has a finished run." in text
    assert "4 / 4 / 4" in text  # finished / with a final score / all, per cell


def test_constant_scores_give_closed_form_aggregates_and_degenerate_intervals(tmp_path):
    for task, seed in itertools.product(TASKS, SEEDS):
        write_run(tmp_path / "runs", task, "oracle", "annopref", seed, [(100, 0.2), (200, 0.6), (400, 0.6)])
    result = analyze.analyze([tmp_path / "runs"], tmp_path / "out", last_k=2, reps=REPS)
    agg = result["aggregates"][("oracle", "annopref")]
    for name, value in (("mean", 0.6), ("median", 0.6), ("iqm", 0.6), ("optimality_gap", 0.4)):
        assert agg[name] == pytest.approx((value, value, value))
    assert result["improvement"] == {}  # no pebble runs
    assert "no teacher with final scores of both annopref and pebble" in (tmp_path / "out" / "results.md").read_text()


def test_curves_are_the_mean_over_seeds(full_grid):
    runs, _ = find_runs([full_grid])
    cell = [r for r in runs if r.key[:3] == ("walker-walk", "oracle", "pebble")]
    c = figures.curve(cell, REPS)
    np.testing.assert_array_equal(c["step"], [100, 200, 300, 400])
    np.testing.assert_allclose(c["mean"], np.mean([r.scores for r in cell], 0))
    np.testing.assert_array_equal(c["n"], 4)
    np.testing.assert_array_equal(c["labels"], [10, 20, 30, 40])
    assert (c["low"] <= c["mean"] + 1e-12).all() and (c["mean"] <= c["high"] + 1e-12).all()


def test_partial_grid_unfinished_and_missing_runs(tmp_path):
    root = tmp_path / "runs"
    for point in itertools.product(TASKS, ("oracle",), METHODS, SEEDS):
        if point != ("hopper-hop", "oracle", "pebble", 3):  # one run never started
            write_run(root, *point)
    write_run(root, "walker-walk", "noisy", "annopref", 0, [(100, 0.5), (200, 0.5)])  # still training
    write_run(root, "walker-walk", "noisy", "pebble", 0, rows=[{"step": 350, "fps": 1.0}])  # no evaluation yet
    (root / "old").mkdir()
    (root / "old" / "metrics.csv").write_text(",".join(CSV_FIELDS) + "\n")  # a run from before config.yaml
    result = analyze.analyze([root], tmp_path / "out", last_k=3, reps=REPS)
    problems = "\n".join(result["problems"])
    assert "hopper-hop/oracle/pebble: no run for seed 3" in problems
    assert "walker-walk/noisy/annopref/seed0: unfinished, at step 200 of 400 (no final score)" in problems
    assert "walker-walk/noisy/pebble/seed0: no evaluation yet (at step 350 of 400)" in problems
    assert "hopper-hop/noisy/pebble: no run" in problems
    assert "old: metrics.csv without config.yaml" in problems
    assert "oracle/pebble: 1 final score(s) left out" in problems  # walker-walk seed 3 has no hopper-hop partner
    agg = result["aggregates"]
    assert set(agg) == {("oracle", "annopref"), ("oracle", "pebble")}  # noisy has no finished run
    assert agg[("oracle", "pebble")]["runs"] == 3
    assert agg[("oracle", "pebble")]["mean"][0] == pytest.approx(expected_matrix("oracle", "pebble", (0, 1, 2)).mean())
    assert result["per_task"][("walker-walk", "oracle", "pebble")][1] == 4  # per task, every finished run counts
    assert ("walker-walk", "noisy", "annopref") not in result["per_task"]
    for name in ("figure1_curves.png", "figure2_optimality_gap.png", "score_vs_labels.png"):
        assert (tmp_path / "out" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # With --include-unfinished, the running one has a final score (mean of its 2 evaluations).
    result = analyze.analyze([root], tmp_path / "out2", last_k=3, reps=REPS, include_unfinished=True)
    assert result["per_task"][("walker-walk", "noisy", "annopref")][0][0] == pytest.approx(0.5)


def test_a_resumed_run_replaces_the_rows_after_its_checkpoint(tmp_path):
    rows = [
        {"step": 100, "eval/score": 0.1},
        {"step": 200, "eval/score": 0.2, "feedback/labels": 10},
        {"step": 300, "eval/score": 0.9, "feedback/labels": 20},  # logged by the killed run after its checkpoint
        {"step": 200, "fps": 1.0},
        {"step": 300, "eval/score": 0.3},
        {"step": 400, "eval/score": 0.4},
        {"step": 400, "eval/score": 0.5},
    ]  # a finished run resumed once more evaluates again
    run = load_run(write_run(tmp_path, "walker-walk", "oracle", "annopref", 0, rows=rows))
    np.testing.assert_array_equal(run.steps, [100, 300, 400])
    np.testing.assert_allclose(run.scores, [0.1, 0.3, 0.5])
    np.testing.assert_array_equal(run.labels, [0, 0, 0])  # the killed run's labels at 200 and 300 are gone
    assert run.finished


def test_each_evaluation_keeps_the_learned_return_and_alpha_of_its_row(tmp_path):
    rows = [
        {"step": 100, "eval/score": 0.1, "eval/learned_return": 5.0, "alpha": 0.2},
        {"step": 200, "eval/score": 0.9, "eval/learned_return": 99.0, "alpha": 0.9},  # rewound by the resume
        {"step": 200, "alpha": 0.15},
        {"step": 300, "eval/score": 0.3, "alpha": 0.1},
    ]  # no learned return
    run = load_run(write_run(tmp_path, "walker-walk", "oracle", "annopref", 0, rows=rows))
    np.testing.assert_array_equal(run.steps, [100, 300])
    assert sorted(run.extras) == sorted(EVAL_EXTRAS)
    np.testing.assert_allclose(run.extras["eval/learned_return"], [5.0, np.nan])
    np.testing.assert_allclose(run.extras["alpha"], [0.2, 0.1])


def test_cli_writes_everything_and_records_the_command(full_grid, tmp_path, capsys):
    out = tmp_path / "analysis"
    assert analyze.main([str(full_grid), "--out", str(out), "--last-k", "all", "--reps", "50"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "figure1_curves.png",
        "figure2_optimality_gap.png",
        "results.md",
        "score_vs_labels.png",
    ]
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    text = (out / "results.md").read_text()
    assert f"python recipes/analyze.py {full_grid} --out {out} --last-k all --reps 50" in text
    assert "mean `eval/score` of every evaluation" in text
    assert "32 runs" in capsys.readouterr().out


@pytest.mark.parametrize(
    "case, message",
    [
        ("empty", "no runs found under"),
        ("missing_dir", "no such directory"),
        ("bad_row", ", line 3: cannot read the row"),
        ("not_metrics", ": not a metrics.csv of recipes/sac_annopref.py"),
        ("bad_config", ": not a config of recipes/sac_annopref.py (no feedback.teacher)"),
        ("duplicate", "more than one run for a grid point"),
        ("last_k", "--last-k: must be a positive integer or 'all'"),
    ],
)
def test_cli_errors_name_the_problem(tmp_path, capsys, case, message):
    root = tmp_path / "runs"
    root.mkdir()
    args = [str(root), "--out", str(tmp_path / "out"), "--reps", "10"]
    if case == "missing_dir":
        args[0] = str(tmp_path / "nowhere")
    elif case in ("bad_row", "not_metrics", "bad_config"):
        run_dir = write_run(root, "walker-walk", "oracle", "annopref", 0)
        csv_path, lines = run_dir / "metrics.csv", (run_dir / "metrics.csv").read_text().splitlines()
        if case == "bad_row":
            lines[2] = lines[2].replace("100", "one hundred", 1)
            csv_path.write_text("\n".join(lines) + "\n")
        elif case == "not_metrics":
            csv_path.write_text("a,b\n1,2\n")
        else:
            (run_dir / "config.yaml").write_text(
                "method: pebble\nseed: 0\nenv: {name: walker-walk}\ncollector: {total_frames: 10}\n"
            )
        message = f"{run_dir / ('config.yaml' if case == 'bad_config' else 'metrics.csv')}{message}"
    elif case == "duplicate":
        write_run(root / "a", "walker-walk", "oracle", "annopref", 0)
        write_run(root / "b", "walker-walk", "oracle", "annopref", 0)
    elif case == "last_k":
        args += ["--last-k", "0"]
    with pytest.raises(SystemExit) as exit_info:
        analyze.main(args)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err.replace("\n", " ")


def test_a_cut_off_last_line_is_skipped(tmp_path):
    run_dir = write_run(tmp_path, "walker-walk", "oracle", "annopref", 0)
    with (run_dir / "metrics.csv").open("a") as f:
        f.write("450,12.")  # killed while writing
    run = load_run(run_dir)
    assert run.last_step == TOTAL and len(run.scores) == 4
    assert "cut-off last line" in run.notes[0]


# --- the sweeps -------------------------------------------------------------------------------

GRID_KEYS = ("env.name", "feedback.teacher", "method", "seed")


@functools.cache
def sweep_points(name: str) -> tuple[list[list[str]], object]:
    """The overrides of every job hydra's basic sweeper makes from ``+sweeps=<name>``, and that config."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    with initialize_config_dir(config_dir=str(RECIPES), version_base="1.3"):
        cfg = compose("config", overrides=[f"+sweeps={name}"], return_hydra_config=True)
    params = [f"{key}={value}" for key, value in cfg.hydra.sweeper.params.items()]
    (jobs,) = BasicSweeper.split_arguments(OverridesParser.create().parse_overrides(params), None)
    return jobs, cfg


def resolved(cfg, job: list[str]) -> dict:
    """``cfg`` with one job's overrides set (in place), the keys that tell runs apart resolved."""
    for override in job:
        key, value = override.split("=", 1)
        OmegaConf.update(cfg, key, yaml.safe_load(value))
    return {
        "run_dir": cfg.run_dir,
        "sweep": f"{cfg.hydra.sweep.dir}/{cfg.hydra.sweep.subdir}",
        "env_seeds": (cfg.env.seed, cfg.env.eval_seed),
        **{k: OmegaConf.select(cfg, k) for k in GRID_KEYS},
    }


@pytest.mark.parametrize("name, size", [("paper_grid", 3 * 6 * 2 * 10), ("smoke", 6 * 2 * 2)])
def test_sweep_gives_every_grid_point_its_own_run_dir(name, size):
    jobs, cfg = sweep_points(name)
    assert len(jobs) == size
    points = [resolved(cfg, job) for job in jobs]
    for p in points:
        assert (
            p["run_dir"]
            == p["sweep"]
            == (f"runs/{name}/{p['env.name']}/{p['feedback.teacher']}/{p['method']}/seed{p['seed']}")
        )  # hydra's files beside the run's
        assert p["env_seeds"] == (int(f"100{p['seed']}"), int(f"200{p['seed']}"))
    assert len({p["run_dir"] for p in points}) == size
    # Both methods share a seed's env seeds; different seeds have different ones.
    assert len({(p["seed"], p["env_seeds"]) for p in points}) == len({p["seed"] for p in points})
    # A few jobs composed by hydra itself, as the launcher does, agree.
    with initialize_config_dir(config_dir=str(RECIPES), version_base="1.3"):
        for job in (jobs[0], jobs[len(jobs) // 2], jobs[-1]):
            composed = compose("config", overrides=[f"+sweeps={name}", *job], return_hydra_config=True)
            assert resolved(composed, []) == resolved(cfg, job)
            assert isinstance(composed.env.seed, int)


def test_paper_grid_is_the_paper_experiment():
    jobs, cfg = sweep_points("paper_grid")
    grid = {k: set() for k in GRID_KEYS}
    for key, value in (override.split("=", 1) for job in jobs for override in job):
        grid[key].add(value)
    assert grid == {
        "env.name": {"walker-walk", "cheetah-run", "hopper-hop"},
        "feedback.teacher": {"oracle", "noisy", "mistake", "skip", "equal", "myopic"},
        "method": {"annopref", "pebble"},
        "seed": {str(s) for s in range(10)},
    }
    assert cfg.collector.total_frames == 2_000_000 and cfg.feedback.max == 700  # the recipe's paper defaults
    _, smoke = sweep_points("smoke")
    assert smoke.threads == 1 and smoke.logger.backend == "csv" and smoke.env.frame_skip == 4  # quick preset
    assert smoke.collector.total_frames < 5000
    for grid_cfg in (cfg, smoke):  # both grids run the paper's loss, not the quick preset's contribution variant
        assert grid_cfg.reward.explanation == "saliency" and grid_cfg.reward.structural_coef == 0.1


def test_launchers_compose():
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    with initialize_config_dir(config_dir=str(RECIPES), version_base="1.3"):
        cases = {
            ("hydra/launcher=joblib",): "JoblibLauncher",
            ("hydra/launcher=submitit_slurm",): "SlurmLauncher",
            ("+sweeps/launcher=joblib",): "JoblibLauncher",
            ("+sweeps/launcher=slurm", "hydra.launcher.partition=cpu"): "SlurmLauncher",
        }
        for overrides, launcher in cases.items():
            cfg = compose("config", overrides=["+sweeps=paper_grid", *overrides], return_hydra_config=True)
            assert cfg.hydra.launcher._target_.endswith(launcher), overrides
        assert cfg.resume and cfg.threads == cfg.hydra.launcher.cpus_per_task
        assert cfg.hydra.launcher.max_num_timeout > 0  # requeued at the time limit, then resumed
        assert cfg.hydra.launcher.setup == [f"export PYTHONPATH={Path.cwd()}:$PYTHONPATH"]  # finds recipes.*


def test_wandb_sweep_runs_the_same_grid():
    utils = pytest.importorskip("wandb.sdk.launch.sweeps.utils")
    spec = utils.load_sweep_config(str(RECIPES / "sweeps" / "wandb" / "paper_grid.yaml"))
    assert spec["method"] == "grid" and spec["program"] == "recipes/sac_annopref.py"
    names = list(spec["parameters"])
    values = [spec["parameters"][n]["values"] for n in names]
    jobs, _ = sweep_points("paper_grid")
    command = spec["command"]
    fixed = command[command.index("${program}") + 1 : command.index("${args_no_hyphens}")]
    assert fixed[0] == "+sweeps=paper_grid" and "logger.mode=online" in fixed
    agent_jobs = set()
    for point in itertools.product(*values):
        args = utils.create_sweep_command_args({"args": {n: {"value": v} for n, v in zip(names, point)}})
        agent_jobs.add(frozenset(args["args_no_hyphens"]))  # what the agent puts in place of ${args_no_hyphens}
    # The same override strings as hydra's multirun jobs, so the same configs and run_dirs (tested above).
    assert agent_jobs == {frozenset(job) for job in jobs}


@pytest.mark.parametrize(
    "overrides, label",
    [
        ({"method": "pebble"}, "pebble"),
        ({"method": "annopref"}, "annopref"),
        ({"method": "annopref", "reward.annotation_coef": 0.0, "reward.structural_scope": "all"}, "structural-only"),
        ({"method": "annopref", "reward.explanation": "contribution"}, "annopref-contribution"),
        (
            {"method": "annopref", "reward.explanation": "contribution", "feedback.oracle": "random"},
            "annopref-contribution+random-marks",
        ),
        ({"method": "annopref", "feedback.oracle": "random"}, "annopref+random-marks"),
        (
            {"method": "annopref", "reward.explanation": "contribution", "reward.standardize": True},
            "annopref-contribution (standardized reward)",
        ),
        ({"method": "pebble", "reward.standardize": True}, "pebble (standardized reward)"),
        ({"method": "sac", "reward.standardize": True}, "sac"),
    ],
)
def test_loss_variants_and_controls_get_their_own_label(overrides, label):
    cfg = {
        "reward.annotation_coef": 0.25,
        "reward.structural_scope": "annotated",
        "reward.explanation": "saliency",
        "feedback.oracle": "auto",
        **overrides,
    }
    assert method_label(cfg) == label
