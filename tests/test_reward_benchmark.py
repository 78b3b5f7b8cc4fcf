"""The reward-learning benchmark: its data, its scores, paired runs and its report."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

import torchrl_annopref.hooks.reward_trainer as reward_trainer
from recipes import reward_benchmark as rb
from recipes import reward_report
from recipes.checkpoint import save_replay_buffer
from recipes.reward_dataset import load_trajectories, save_trajectories
from torchrl_annopref import RewardModelEnsemble

RECIPES = Path(__file__).resolve().parents[1] / "recipes"

EPISODES, LENGTH, OBS, ACT = 8, 60, 3, 2
ENV = {"name": "toy", "frame_skip": 10}


def toy_transitions(seed=0) -> TensorDict:
    """Episodes of 60 steps whose true reward is the first observation feature."""
    g = torch.Generator().manual_seed(seed)
    n = EPISODES * LENGTH
    obs = torch.randn(n, OBS, generator=g)
    done = (torch.arange(n) % LENGTH == LENGTH - 1).unsqueeze(-1)
    return TensorDict(
        {
            "observation": obs,
            "action": torch.randn(n, ACT, generator=g),
            "next": {
                "reward": obs[:, :1].clone(),
                "done": done,
                "terminated": torch.zeros_like(done),
                "truncated": done,
            },
        },
        batch_size=[n],
    )


@pytest.fixture(scope="module")
def task():
    return rb.TaskData.from_transitions(toy_transitions(), ENV)


TINY = rb.Grid(tasks=["toy"], seeds=2, budgets=[4, 8], conditions=["pebble", "paper"], hidden=8, steps_per_round=3)


def test_split_alternates_episodes_and_test_pairs_lie_in_held_out_episodes(task):
    assert task.train.batch_size[0] == task.test_steps.batch_size[0] == EPISODES * LENGTH // 2
    # Even episodes train, odd ones test: episode 0 starts the training half, episode 1 the held-out one.
    full = toy_transitions()
    assert torch.equal(task.train["observation"][:LENGTH], full["observation"][:LENGTH])
    assert torch.equal(task.test_steps["observation"][:LENGTH], full["observation"][LENGTH : 2 * LENGTH])
    index = task.test_pairs["segment_0", "step_index"]
    assert torch.equal(task.test_pairs["segment_0", "observation"], task.test_steps["observation"][index])
    assert task.mean_episode_return == pytest.approx(float(task.train["next", "reward"].sum()) / (EPISODES // 2))


def test_scores_match_an_independent_computation(task):
    ensemble = RewardModelEnsemble(OBS, ACT, num_members=2, num_cells=8, depth=1, seed=3)
    accuracy, correlation, scale = rb.scores(ensemble, task)
    members = [ensemble.member_module(i) for i in range(2)]

    def reward(obs, act):  # the members as plain nn.Sequential, averaged
        x = torch.cat([obs, act], -1)
        return torch.stack([m(x).squeeze(-1) for m in members]).mean(0)

    with torch.no_grad():
        pairs = task.test_pairs
        learned = [reward(pairs[s, "observation"], pairs[s, "action"]).sum(-1) for s in ("segment_0", "segment_1")]
        true = [pairs[s, "env_reward"].sum(-1) for s in ("segment_0", "segment_1")]
        steps = reward(task.test_steps["observation"], task.test_steps["action"]).numpy()
    agree = [(l1 > l0) == (t1 > t0) for l0, l1, t0, t1 in zip(*learned, *true) if t0 != t1]
    assert accuracy == pytest.approx(np.mean(agree), abs=1e-6)
    expected = np.corrcoef(steps, task.test_steps["next", "reward"].reshape(-1).numpy())[0, 1]
    assert correlation == pytest.approx(expected, abs=1e-5)
    assert scale == pytest.approx(np.std(steps, ddof=1), rel=1e-5)


@pytest.mark.parametrize("fixed", [True, False])
def test_a_round_trains_a_fixed_number_of_updates_or_until_the_accuracy_target(task, monkeypatch, fixed):
    histories = []
    original = reward_trainer.train_reward_model  # what the benchmark's RewardTrainer calls

    def spy(*args, **kwargs):
        histories.append(original(*args, **kwargs))
        return histories[-1]

    monkeypatch.setattr(reward_trainer, "train_reward_model", spy)
    grid = rb.Grid(
        tasks=["toy"],
        seeds=1,
        budgets=[40, 80],
        conditions=["pebble"],
        hidden=8,
        steps_per_round=7,
        fixed_updates=fixed,
    )
    rb.run_job(rb.Job("toy", "oracle", "pebble", 0, (40, 80)), grid, task)
    updates = [h[-1]["updates"] for h in histories]
    if fixed:
        assert updates == [7, 7]
    else:  # B-Pref's rule: whole epochs (2 and 3 minibatches of 32), ceil(7 / batches) of them at most
        assert updates[0] in (2, 4, 6, 8) and updates[1] in (3, 6, 9)
        assert all(h[-1]["preference_accuracy"] >= 0.97 or len(h) == -(-7 // b) for h, b in zip(histories, (2, 3)))


def test_a_run_reaches_every_budget_and_is_reproducible(task):
    job = rb.Job("toy", "skip", "paper", 0, (4, 8))  # the skip teacher drops pairs: asked again
    rows = rb.run_job(job, TINY, task)
    assert [r["labels"] for r in rows] == [4, 8]
    again = rb.run_job(job, TINY, task)
    strip = lambda rs: [{k: v for k, v in r.items() if k != "seconds"} for r in rs]  # noqa: E731
    assert strip(rows) == strip(again)


def test_conditions_of_one_seed_see_the_same_labels(task, monkeypatch):
    stored = {}
    original = rb.PreferenceBuffer.extend

    def spy(self, queries):
        stored.setdefault(spy.condition, []).append(queries.clone())
        return original(self, queries)

    monkeypatch.setattr(rb.PreferenceBuffer, "extend", spy)
    for condition in ("pebble", "paper", "paper+random"):
        spy.condition = condition
        rb.run_job(rb.Job("toy", "noisy", condition, 1, (4, 8)), TINY, task)
    first = [torch.cat([q["segment_0", "observation"] for q in stored[c]]) for c in stored]
    labels = [torch.cat([q["preference"] for q in stored[c]]) for c in stored]
    assert all(torch.equal(first[0], f) for f in first) and all(torch.equal(labels[0], y) for y in labels)
    marks = {c: torch.cat([q["segment_0", "explanation"] for q in stored[c]]) for c in ("paper", "paper+random")}
    assert torch.equal(marks["paper"].sum(-1), marks["paper+random"].sum(-1))  # same counts
    assert not torch.equal(marks["paper"], marks["paper+random"])  # other steps
    assert "explanation" not in stored["pebble"][0]["segment_0"].keys()  # PEBBLE gets no marks


def test_grid_jobs_cover_conditions_teachers_and_ablations():
    grid = rb.Grid(
        tasks=["a", "b"],
        seeds=2,
        budgets=[5],
        conditions=["pebble", "paper"],
        teachers=["noisy"],
        teacher_conditions=["pebble"],
        teacher_seeds=1,
        ablations=["paper a1=1"],
        ablation_task="a",
        ablation_budgets=[3],
    )
    jobs = rb.jobs(grid)
    assert len(jobs) == 2 * 2 * 2 + 2 * 1 * 1 * 1 + 1 * 2
    assert len(set(jobs)) == len(jobs)
    assert {j.budgets for j in jobs if j.condition == "paper a1=1"} == {(3,)}


def rows_for(values: dict[str, list[float]], labels=(25, 100)) -> list[dict]:
    return [
        {
            "task": "walker-walk",
            "teacher": "oracle",
            "condition": c,
            "seed": s,
            "labels": b,
            "accuracy": v + 0.01 * b,
            "correlation": v,
            "reward_scale": 2 * v,
            "seconds": 1.0,
        }
        for c, per_seed in values.items()
        for s, v in enumerate(per_seed)
        for b in labels
    ]


def test_report_pairs_by_seed_and_says_the_verdict(tmp_path):
    rows = rows_for(
        {
            "pebble": [0.5, 0.6, 0.7, 0.8],
            "structural_only": [0.6, 0.7, 0.8, 0.9],  # +0.1 for every seed
            "paper": [0.6, 0.7, 0.8, 0.9],
            "paper+random": [0.6, 0.7, 0.8, 0.9],
            "contribution": [0.4, 0.5, 0.6, 0.7],  # -0.1 for every seed
        }
    )
    reward_report.write_report(rows, tmp_path, "python recipes/reward_benchmark.py --test", **rb.REPORT_ORDER)
    text = (tmp_path / "results.md").read_text()
    assert "| walker-walk | correlation | structural_only − pebble | 0.100 [0.100, 0.100] | better |" in text
    assert "| walker-walk | correlation | paper − paper+random | 0.000 [0.000, 0.000] | no difference shown |" in text
    assert "| walker-walk | accuracy | contribution − pebble | -0.100 [-0.100, -0.100] | worse |" in text
    # The per-budget table: the mean over seeds at 25 labels is 0.65 + 0.25 for PEBBLE's accuracy.
    assert "| pebble | 0.900 [" in text
    scale_table = text.split("## learned reward scale")[1].split("##")[0]
    assert "| pebble | 1.300 [" in scale_table  # 2 x the mean of 0.5 ... 0.8, tabled without a verdict
    assert "| reward_scale |" not in text
    assert (tmp_path / "reward_benchmark.png").stat().st_size > 10_000


def test_dataset_round_trip_and_refusals(tmp_path):
    transitions = toy_transitions()
    run_dir = tmp_path / "run"
    replay = ReplayBuffer(storage=LazyTensorStorage(1000))
    replay.extend(transitions)
    run_dir.mkdir()
    name, digests = save_replay_buffer(replay, run_dir)
    torch.save({"replay_buffer": name, "replay_digests": digests}, run_dir / "checkpoint.pt")
    cfg = {
        "method": "sac",
        "seed": 0,
        "env": ENV,
        "replay_buffer": {"size": 1000},
        "optim": {"batch_size": 4},
        "collector": {"total_frames": len(transitions)},
    }
    OmegaConf.save(cfg, run_dir / "config.yaml")
    save_trajectories(run_dir, tmp_path / "toy.pt")
    loaded, env = load_trajectories(tmp_path / "toy.pt")
    assert env == ENV
    assert (loaded == transitions.select(*loaded.keys(True, True))).all()
    OmegaConf.save({**cfg, "method": "pebble"}, run_dir / "config.yaml")
    with pytest.raises(ValueError, match="method=pebble run; the benchmark needs the true rewards"):
        save_trajectories(run_dir, tmp_path / "x.pt")
    with pytest.raises(FileNotFoundError, match="config.yaml is missing"):
        save_trajectories(tmp_path, tmp_path / "x.pt")


def test_cli_names_a_missing_trajectory_set(capsys):
    with pytest.raises(SystemExit):
        rb.main(["--tasks", "no-such-task"])
    assert "no trajectory set for ['no-such-task']" in capsys.readouterr().err


def test_shipped_trajectory_sets_load():
    for path in sorted(rb.DATA.glob("*.pt")):
        if path.stem.endswith("_expert"):
            continue
        task = rb.TaskData.load(path.stem)
        assert task.test_pairs.batch_size[0] == rb.TEST_PAIRS
        returns = task.train["next", "reward"].reshape(-1, 1000 // task.env["frame_skip"]).sum(-1)
        assert returns.max() > 2 * returns.min() + 1  # the set spans stages of training


def test_a_resumed_grid_keeps_its_rows_and_runs_only_the_missing_jobs(tmp_path):
    grid = rb.Grid(tasks=["walker-walk"], seeds=1, budgets=[5], conditions=["pebble"], hidden=8, steps_per_round=2)
    first = rb.run_grid(grid, tmp_path, workers=1)
    before = (tmp_path / "results.csv").read_text()
    grid.conditions, grid.seeds = ["pebble", "contribution"], 2
    rows = rb.run_grid(grid, tmp_path, workers=1, resume=True)
    after = (tmp_path / "results.csv").read_text()
    assert after.startswith(before)  # appended, nothing rewritten
    stored = reward_report.read_rows(tmp_path / "results.csv")
    assert sorted((r["condition"], r["seed"]) for r in stored) == [
        ("contribution", 0),
        ("contribution", 1),
        ("pebble", 0),
        ("pebble", 1),
    ]
    assert len(rows) == 4 and rows[0]["accuracy"] == pytest.approx(first[0]["accuracy"])


def test_resume_refuses_another_grid_but_not_another_worker_count():
    assert rb._results_of("python recipes/reward_benchmark.py --grid protocol --workers 1 --out x") == rb._results_of(
        "python recipes/reward_benchmark.py --grid protocol --workers=2 --out x"
    )
    assert rb._results_of("python recipes/reward_benchmark.py --grid protocol --out x") != rb._results_of(
        "python recipes/reward_benchmark.py --grid protocol --paper-model --out x"
    )
