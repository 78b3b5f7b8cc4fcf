"""The label-cost report: its figures against numpy, its files, its command line."""

import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from test_human_api import mask
from torchrl_annopref.human import QueryQueue
from torchrl_annopref.human.report import summarize_label_costs, write_label_cost_report
from torchrl_annopref.human.testing import random_pending_queries


@pytest.fixture
def answered(tmp_path):
    """Two rounds of four; round 2 with proposals; times set by hand in the database."""
    queue = QueryQueue(tmp_path / "run")
    plain = queue.publish(random_pending_queries(4, seed=0), round_index=0)
    proposed = random_pending_queries(4, seed=1)
    proposed["segment_0", "proposal"] = torch.tensor([mask(1, 2)] * 4)
    proposed["segment_1", "proposal"] = torch.tensor([mask(3)] * 4)
    assisted = queue.publish(proposed, round_index=1)
    answers = [  # (qid, choice, marks 0, marks 1, toggles, labeller, seconds)
        (plain[0], "left", mask(1), mask(), 1, "a", 12.0),
        (plain[1], "right", mask(2, 3), mask(4), 3, "a", 20.0),
        (plain[2], "skip", None, None, 0, "b", 3.0),
        (plain[3], "equal", mask(), mask(0), 1, "b", 9.0),
        (assisted[0], "left", mask(1, 2), mask(3), 0, "a", 4.0),
        (assisted[1], "left", mask(1), mask(3, 5), 2, "a", 6.0),
        (assisted[2], "right", mask(), mask(), 3, "b", 5.0),
        (assisted[3], "right", mask(1, 2), mask(3), 0, "b", 2.0),
    ]
    for qid, choice, e0, e1, toggles, labeller, _ in answers:
        queue.mark_shown(qid, labeller)
        queue.add_label(
            qid,
            choice,
            e0,
            e1,
            labeller=labeller,
            toggles=toggles,
            annotated=True if choice != "skip" and not (e0 and any(e0)) and not (e1 and any(e1)) else None,
        )
    import sqlite3

    with sqlite3.connect(queue.path) as conn:  # seconds from shown to answered, as given above
        for qid, *_, seconds in answers:
            conn.execute("UPDATE labels SET shown = created - ? WHERE qid = ?", (seconds, qid))
    return queue, answers


def test_the_summary_matches_an_independent_computation(answered):
    queue, answers = answered
    costs = queue.label_costs()
    labels = [a for a in answers if a[1] != "skip"]
    seconds = [a[6] for a in labels]
    marks = [sum(a[2]) + sum(a[3]) for a in labels]
    s = summarize_label_costs(costs)
    assert s["labels"] == 7 and s["with_proposals"] == 4
    assert s["seconds_median"] == pytest.approx(np.median(seconds))
    assert s["seconds_p90"] == pytest.approx(np.percentile(seconds, 90))
    assert s["seconds_per_mark"] == pytest.approx(np.median([x / m for x, m in zip(seconds, marks) if m]))
    assert s["toggles_per_label"] == pytest.approx(np.mean([a[4] for a in labels]))
    # proposed per answer: steps {0:1, 0:2, 1:3}; finals as above
    kept = [3, 2, 0, 3]
    final = [3, 3, 0, 3]
    assert s["precision"] == pytest.approx(sum(kept) / (3 * 4))
    assert s["recall"] == pytest.approx(sum(kept) / sum(final))
    round_1 = summarize_label_costs([c for c in costs if c["round"] == 0])
    assert math.isnan(round_1["precision"]) and round_1["labels"] == 3


def test_the_report_writes_its_tables_and_figure(answered, tmp_path):
    queue, _ = answered
    path = write_label_cost_report(queue.run_dir, tmp_path / "out")
    text = path.read_text()
    assert "| all | 7 |" in text and "| round 1 | 3 |" in text and "| round 2 | 4 |" in text
    assert "| labeller a | 4 |" in text and "| labeller b | 3 |" in text
    png = (tmp_path / "out" / "label_cost.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_command_line_writes_beside_the_queue_and_refuses_a_folder_without_one(answered, tmp_path):
    queue, _ = answered
    run = subprocess.run(
        [sys.executable, "-m", "torchrl_annopref.human.report", str(queue.run_dir)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert (queue.run_dir / "human" / "label_cost.md").exists() and (
        queue.run_dir / "human" / "label_cost.png"
    ).exists()
    bad = subprocess.run(
        [sys.executable, "-m", "torchrl_annopref.human.report", str(tmp_path / "nothing")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "has no human/ folder" in bad.stderr
