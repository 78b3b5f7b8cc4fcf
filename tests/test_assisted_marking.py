"""benchmarks/bench_assisted_marking.py: the scripted person's counts, its marks, and the benchmark's core on a toy task."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from benchmarks import bench_assisted_marking as bench
from recipes import reward_benchmark as rb
from torchrl_annopref import GroundTruthOracle, MarkRestrictions, propose_marks

ROOT = Path(__file__).resolve().parents[1]

T = 10
FIFTH = MarkRestrictions(fraction=0.2)  # 2 steps a segment


class FirstFeatureReward(nn.Module):
    """One member whose reward of a step is its first observation feature."""

    def __init__(self):
        super().__init__()
        self.unit = nn.Parameter(torch.ones(()))

    def member_rewards(self, observation, action):
        return (observation[..., 0] * self.unit)[None]


def marked_queries(n=6, seed=0):
    """Labelled queries [n] whose intended marks are the ground-truth oracle's (2 of 10 steps a segment)."""
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {
            s: {
                "observation": torch.randn(n, T, 3, generator=g),
                "action": torch.randn(n, T, 1, generator=g),
                "env_reward": torch.randn(n, T, generator=g),
            }
            for s in ("segment_0", "segment_1")
        },
        batch_size=[n],
    )
    td["preference"] = torch.tensor([0.0, 1.0])[torch.randint(2, (n,), generator=g)]
    return GroundTruthOracle(FIFTH)(td)


def intent_of(td):
    return torch.stack([td["segment_0", "explanation"], td["segment_1", "explanation"]], 1)


def test_the_person_marks_from_nothing_first_then_counts_toggles_from_each_kind_of_proposals():
    model, person = FirstFeatureReward(), bench.SimulatedLabeller(restrictions=FIFTH)
    first = marked_queries(seed=0)
    person(first, model)
    assert person.rounds[0] == {
        "queries": 6,
        "annotated": 6,
        "intended": 24,
        "shown": False,
        "accepted": 0,
        **{f"{m}_{c}": v for m in ("predicted", "given") for c, v in (("toggles", 24), ("kept", 0), ("proposed", 0))},
    }
    second = marked_queries(seed=1)
    second["annotated"][0] = False  # an unannotated query is not counted
    second["segment_0", "explanation"][0] = False
    second["segment_1", "explanation"][0] = False
    intent = intent_of(second).clone()
    person(second, model)
    counts = person.rounds[1]
    assert counts["shown"] and counts["annotated"] == 5 and counts["intended"] == 20
    for mode in ("predicted", "given"):
        proposals = propose_marks(model, second, FIFTH, preference=mode)[1:]
        assert counts[f"{mode}_toggles"] == int((proposals ^ intent[1:]).sum())
        assert counts[f"{mode}_kept"] == int((proposals & intent[1:]).sum())
        assert counts[f"{mode}_proposed"] == 20
        # Both mark k steps a segment: the cut is 2 x precision - 1.
        cut = 1 - counts[f"{mode}_toggles"] / counts["intended"]
        assert cut == pytest.approx(2 * counts[f"{mode}_kept"] / counts[f"{mode}_proposed"] - 1)
    assert torch.equal(intent_of(second), intent)  # the checked person stores its intent
    # The model is the queries' first feature, not their true reward: the proposals differ from the intent.
    assert 0 < counts["given_kept"] < 20


@pytest.mark.parametrize("mode", ["predicted", "given"])
def test_an_unchecked_person_stores_the_proposals_of_the_labels_it_accepts(mode):
    model = FirstFeatureReward()
    always = bench.SimulatedLabeller(1.0, mode, restrictions=FIFTH)
    half = bench.SimulatedLabeller(0.5, mode, seed=3, restrictions=FIFTH)
    for person in (always, half):
        first = marked_queries(seed=0)
        intent = intent_of(first).clone()
        person(first, model)
        assert torch.equal(intent_of(first), intent) and person.rounds[0]["accepted"] == 0  # nothing proposed yet
    queries = marked_queries(n=200, seed=1)
    intent = intent_of(queries).clone()
    proposals = propose_marks(model, queries, FIFTH, preference=mode)
    always(queries.clone(), model)  # a copy: `half` labels the same queries below
    assert always.rounds[1]["accepted"] == 200
    stored = half(queries, model)
    accepted = (intent_of(stored) != intent).any(-1).any(-1)
    assert torch.equal(intent_of(stored)[accepted], proposals[accepted])
    assert torch.equal(intent_of(stored)[~accepted], intent[~accepted])
    # Accepted labels whose proposals equal the intent do not show as changed.
    assert int(accepted.sum()) <= half.rounds[1]["accepted"] and 70 < half.rounds[1]["accepted"] < 130


def toy_task() -> rb.TaskData:
    """Episodes of 60 steps whose true reward is the first observation feature, as the reward benchmark's tests."""
    g = torch.Generator().manual_seed(0)
    n = 8 * 60
    obs = torch.randn(n, 3, generator=g)
    done = (torch.arange(n) % 60 == 59).unsqueeze(-1)
    transitions = TensorDict(
        {
            "observation": obs,
            "action": torch.randn(n, 2, generator=g),
            "next": {
                "reward": obs[:, :1].clone(),
                "done": done,
                "terminated": torch.zeros_like(done),
                "truncated": done,
            },
        },
        batch_size=[n],
    )
    return rb.TaskData.from_transitions(transitions, {"name": "toy", "frame_skip": 10})


@pytest.fixture(scope="module")
def toy_rows():
    """Every variant's rows on the toy task, two seeds; one torch thread (small nets on a shared machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    task = toy_task()
    protocol = bench.Protocol(fixed_updates=5)
    yield (
        [
            row
            for variant in bench.VARIANTS
            for seed in (0, 1)
            for row in bench.run_variant("toy", task, seed, variant, protocol, budgets=(6, 12))
        ],
        task,
        protocol,
    )
    torch.set_num_threads(threads)


def test_the_checked_person_trains_the_reward_benchmarks_contribution_run_unchanged(toy_rows):
    rows, task, protocol = toy_rows
    plain = rb.run_job(rb.Job("toy", "oracle", "contribution", 1, (6, 12)), protocol.grid(["toy"]), task)
    checked = [r for r in rows if r["variant"] == "checked" and r["seed"] == 1]
    assert [(r["accuracy"], r["correlation"]) for r in checked] == [(r["accuracy"], r["correlation"]) for r in plain]
    pebble = rb.run_job(rb.Job("toy", "oracle", "pebble", 1, (6, 12)), protocol.grid(["toy"]), task)
    assert [r["accuracy"] for r in rows if r["variant"] == "pebble" and r["seed"] == 1] == [
        r["accuracy"] for r in pebble
    ]
    assert [r["shown"] for r in checked] == [False, True]
    assert [r["annotated"] for r in checked] == [6, 6] and [r["intended"] for r in checked] == [60, 60]


def test_unchecked_acceptance_changes_the_learned_reward_after_the_first_round(toy_rows):
    rows = toy_rows[0]

    def scores(variant, labels):
        return [(r["accuracy"], r["correlation"]) for r in rows if r["variant"] == variant and r["labels"] == labels]

    assert scores("unchecked p=1.0 predicted", 6) == scores("checked", 6)  # no proposals in the first round
    assert scores("unchecked p=1.0 predicted", 12) != scores("checked", 12)
    assert all(r["accepted"] == 6 for r in rows if r["variant"].startswith("unchecked p=1.0") and r["labels"] == 12)


def test_the_report_tables_every_budget_and_variant(toy_rows, monkeypatch):
    rows = toy_rows[0]
    monkeypatch.setattr(bench, "BUDGETS", (6, 12))
    text = bench.report(rows, ["toy"], "python benchmarks/bench_assisted_marking.py --test")
    assert "Made by `python benchmarks/bench_assisted_marking.py --test`: 1 task(s) (toy), 2 seeds." in text
    assert "| toy | 6 | 10.00 [10.00, 10.00] | 10.00 [10.00, 10.00] | 0.00 [0.00, 0.00] |" in text
    assert "| toy | 6 |" in text and "| toy | 12 |" in text and "none shown" in text
    for variant in bench.VARIANTS:
        assert text.count(f"| {variant} |") == 2  # accuracy and correlation
    checked = [r for r in rows if r["variant"] == "checked" and r["labels"] == 12]
    toggles = sum(r["given_toggles"] / r["annotated"] for r in checked) / len(checked)
    assert f"| {toggles:.2f} [" in text.split("## Accepting")[0]
