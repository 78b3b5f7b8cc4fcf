"""The TorchRL-SAC example: annotated PEBBLE in at most 15 added lines, and those lines are what the docs show."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "recipes" / "examples" / "torchrl_sac_annopref.py"
TAG = "  # annopref"  # a code comment, not the mentions of it in the docstring

SHORT_RUN = [
    "env.name=Pendulum-v1",
    "collector.total_frames=3000",
    "collector.init_random_frames=500",
    "collector.frames_per_batch=250",
    "replay_buffer.size=5000",
    "optim.batch_size=64",
    "network.hidden_sizes=[32,32]",
    "logger.eval_iter=1500",
    "feedback.start=1000",
    "feedback.every=1000",
    "feedback.per_round=10",
    "feedback.max=20",
    "feedback.segment_length=25",
    "optim.utd_ratio=0.25",
]


def tagged_lines(source: str) -> list[str]:
    return [line for line in source.splitlines() if TAG in line]


def load(source: str, name: str):
    """The example's module from ``source`` (its hydra config is read from the examples folder)."""
    spec = importlib.util.spec_from_loader(name, loader=None, origin=str(EXAMPLE))
    module = importlib.util.module_from_spec(spec)
    exec(compile(source, str(EXAMPLE), "exec"), module.__dict__)
    return module


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: on a shared 2-core machine a second one makes these small nets several times slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def config(*overrides):
    with initialize_config_dir(str(EXAMPLE.parent), version_base="1.3"):
        return compose("torchrl_sac_annopref", overrides=[*SHORT_RUN, *overrides])


def test_annotated_pebble_is_at_most_15_added_lines_and_the_docs_show_exactly_them():
    added = tagged_lines(EXAMPLE.read_text())
    assert 0 < len(added) <= 15
    docs = (ROOT / "docs" / "torchrl_integration.md").read_text()
    diff = re.search(r"```diff\n(.*?)```", docs, re.S).group(1).splitlines()
    assert [line[1:] for line in diff if line.startswith("+")] == added


def test_the_example_gathers_labels_trains_the_reward_and_relabels_the_replay_buffer(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = load(EXAMPLE.read_text(), "torchrl_sac_annopref").train(config(f"feedback.labels={tmp_path / 'labels'}"))
    rounds = [m for m in out["history"] if "feedback/labels" in m]
    assert [m["feedback/labels"] for m in rounds] == [10, 20]
    assert rounds[0]["feedback/critic_reset"] == 1.0 and all(m["reward/epoch"] >= 0 for m in rounds)
    assert any("eval/reward" in m for m in out["history"]) and out["history"][-1]["frames"] == 3000
    # Every stored transition carries the final reward model's reward, and its true reward apart.
    stored = out["replay_buffer"][:]
    ensemble = out["train_env"].transform[-1].reward_model
    learned = ensemble.member_rewards(stored["observation"], stored["action"]).mean(0).unsqueeze(-1)
    torch.testing.assert_close(stored["next", "reward"], learned)
    assert not torch.allclose(stored["next", "env_reward"], learned)
    assert (tmp_path / "labels").is_dir()  # the durable preference buffer


def test_without_the_tagged_lines_it_is_plain_sac():
    source = "\n".join(line for line in EXAMPLE.read_text().splitlines() if TAG not in line)
    assert "torchrl_annopref" not in source
    out = load(source, "torchrl_sac").train(config("collector.total_frames=1000"))
    assert out["history"][-1]["frames"] == 1000 and "env_reward" not in out["replay_buffer"][:]["next"].keys()
