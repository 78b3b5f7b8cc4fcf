"""train_reward_model: B-Pref's stopping rule, a fixed number of updates, the epoch averages."""

from __future__ import annotations

import pytest
import torch

from conftest import make_queries
from torchrl_annopref import AnnotatedPreferenceLoss, PreferenceBuffer, RewardModelEnsemble, train_reward_model


class CountingAdamW(torch.optim.AdamW):
    def __init__(self, params):
        super().__init__(params, lr=1e-3)
        self.steps = 0

    def step(self, closure=None):
        self.steps += 1
        return super().step(closure)


def setup(n=40, seed=0):
    buffer = PreferenceBuffer(64)
    buffer.extend(make_queries(n, T=5, obs_dim=3, act_dim=2, seed=seed))
    loss = AnnotatedPreferenceLoss(
        RewardModelEnsemble(3, 2, num_members=2, num_cells=8, depth=1, seed=seed),
        generator=torch.Generator().manual_seed(seed),
    )
    return buffer, loss, CountingAdamW(loss.parameters())


@pytest.mark.parametrize("max_updates", [1, 3, 4, 7, 12])
def test_max_updates_makes_exactly_that_many_updates(max_updates):
    buffer, loss, optimizer = setup()  # 40 queries, batches of 16: 3 updates an epoch
    history = train_reward_model(
        loss, buffer, optimizer, batch_size=16, max_epochs=100, target_accuracy=None, max_updates=max_updates
    )
    assert optimizer.steps == max_updates == history[-1]["updates"]
    assert len(history) == -(-max_updates // 3)  # the last epoch may be cut short
    assert [h["updates"] for h in history[:-1]] == [3 * (i + 1) for i in range(len(history) - 1)]


def test_without_a_target_every_epoch_runs():
    buffer, loss, optimizer = setup()
    history = train_reward_model(loss, buffer, optimizer, batch_size=16, max_epochs=6, target_accuracy=None)
    assert [h["epoch"] for h in history] == list(range(6)) and optimizer.steps == 18


def test_training_stops_after_the_first_epoch_at_the_target_accuracy():
    buffer, loss, optimizer = setup(seed=2)  # starts at 42 % training accuracy
    target = 0.55
    history = train_reward_model(loss, buffer, optimizer, batch_size=16, max_epochs=300, target_accuracy=target)
    accuracies = [h["preference_accuracy"] for h in history]
    assert accuracies[-1] >= target and all(a < target for a in accuracies[:-1])
    assert 1 < len(history) < 300  # reached after some epochs, not run out


def test_epoch_metrics_are_minibatch_averages_weighted_by_size_and_by_decisive_labels():
    buffer, loss, _ = setup()
    generator = torch.Generator().manual_seed(3)
    reference, reference_loss = setup()[:2]  # an identical model trained by hand, step by step
    reference_loss.load_state_dict(loss.state_dict())
    optimizer = torch.optim.SGD(loss.parameters(), lr=0.1)
    reference_optimizer = torch.optim.SGD(reference_loss.parameters(), lr=0.1)
    [metrics] = train_reward_model(
        loss, buffer, optimizer, batch_size=16, max_epochs=1, target_accuracy=None, generator=generator
    )
    totals, sizes, correct, decisive = [], [], 0.0, 0.0
    for batch in reference.iterate(16, generator=torch.Generator().manual_seed(3)):
        out = reference_loss(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        reference_optimizer.zero_grad()
        total.backward()
        reference_optimizer.step()
        totals.append(float(total.detach())), sizes.append(batch.shape[0])
        n = float((batch["preference"] != 0.5).sum())
        correct, decisive = correct + float(out["preference_accuracy"]) * n, decisive + n
    assert sizes == [16, 16, 8]
    assert metrics["loss"] == pytest.approx(sum(t * s for t, s in zip(totals, sizes)) / 40, rel=1e-6)
    assert metrics["preference_accuracy"] == pytest.approx(correct / decisive, rel=1e-6)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"max_updates": 0}, "max_updates must be a positive int"),
        ({"max_epochs": 0}, "max_epochs must be a positive int"),
        ({"target_accuracy": 0.0}, r"target_accuracy must be in \(0, 1\], got 0.0"),
        ({"target_accuracy": 1.5}, r"target_accuracy must be in \(0, 1\], got 1.5"),
    ],
)
def test_bad_arguments_are_refused_by_name(kwargs, message):
    buffer, loss, optimizer = setup()
    with pytest.raises(ValueError, match=message):
        train_reward_model(loss, buffer, optimizer, **kwargs)
    assert optimizer.steps == 0


def test_an_empty_buffer_is_refused():
    _, loss, optimizer = setup()
    with pytest.raises(ValueError, match="the PreferenceBuffer is empty"):
        train_reward_model(loss, PreferenceBuffer(4), optimizer)
