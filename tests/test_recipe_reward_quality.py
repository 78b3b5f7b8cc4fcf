"""The recipe logs the learned reward's quality (reward_quality/*) at every feedback round and evaluation."""

import csv
import math

from test_recipe import run, tiny_cfg


def test_the_reward_quality_is_logged_at_every_round_and_evaluation_and_in_range(tmp_path):
    run(tiny_cfg(tmp_path, "eval.reward_quality.transitions=120", "eval.reward_quality.pairs=40"))
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    rounds = [r for r in rows if r["feedback/labels"]]
    evals = [r for r in rows if r["eval/score"]]
    assert len(rounds) == 3 and len(evals) == 2  # 12 labels in rounds of 4; evaluations at 150 and 300 steps
    for row in rounds + evals:
        pearson, spearman, accuracy = (float(row[f"reward_quality/{k}"]) for k in ("pearson", "spearman", "accuracy"))
        assert -1 <= pearson <= 1 and -1 <= spearman <= 1 and 0 <= accuracy <= 1
        assert 0 < float(row["reward_quality/pairs"]) <= 40  # pairs tied on the true return are not counted
    assert not any(r["reward_quality/pearson"] for r in rows if not (r["feedback/labels"] or r["eval/score"]))


def test_a_sac_run_has_no_reward_to_measure(tmp_path):
    run(tiny_cfg(tmp_path, "method=sac"))
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert rows and not any(r["reward_quality/pearson"] for r in rows)
    assert not math.isnan(float(next(r for r in rows if r["eval/score"])["eval/score"]))
