"""Do step explanations make labels worth more? A small, seeded learning check."""

import torch
from tensordict import TensorDict

from torchrl_annopref import AnnotatedPreferenceLoss, PreferenceBuffer, RewardModelEnsemble, train_reward_model

T, OBS, ACT = 20, 3, 1
TARGET = 0.62  # held-out preference accuracy, mean of three seeds


def make_pairs(n, generator):
    """The true reward is observation[0], but only at steps whose flag (last feature) is on."""
    obs = torch.randn(n, 2, T, OBS, generator=generator)
    flag = torch.rand(n, 2, T, generator=generator) < 0.15
    obs[..., -1] = flag.float()
    act = torch.randn(n, 2, T, ACT, generator=generator)
    returns = (flag * obs[..., 0]).sum(-1)
    td = TensorDict({"preference": (returns[:, 1] > returns[:, 0]).float()}, batch_size=[n])
    for i in range(2):
        td[f"segment_{i}", "observation"] = obs[:, i]
        td[f"segment_{i}", "action"] = act[:, i]
        td[f"segment_{i}", "explanation"] = flag[:, i]  # the trainer marks the steps that count
    return td


def held_out_accuracy(num_labels, annotated, seed, test, **loss_options):
    generator = torch.Generator().manual_seed(seed)
    buffer = PreferenceBuffer(num_labels)
    buffer.extend(make_pairs(num_labels, generator))
    ensemble = RewardModelEnsemble(OBS, ACT, num_cells=64, depth=2, seed=seed)
    coefs = {} if annotated else {"annotation_coef": 0.0, "structural_coef": 0.0}
    loss = AnnotatedPreferenceLoss(ensemble, generator=generator, **coefs, **loss_options)  # paper defaults
    train_reward_model(loss, buffer, max_epochs=300, generator=generator)
    with torch.no_grad():
        obs = torch.stack([test["segment_0", "observation"], test["segment_1", "observation"]], 1)
        act = torch.stack([test["segment_0", "action"], test["segment_1", "action"]], 1)
        returns = ensemble.member_rewards(obs, act).mean(0).sum(-1)
    return ((returns[:, 1] > returns[:, 0]).float() == test["preference"]).float().mean().item()


def test_explanations_need_fewer_labels_for_the_same_accuracy():
    test = make_pairs(1000, torch.Generator().manual_seed(999))

    def mean_accuracy(num_labels, annotated, **options):
        return sum(held_out_accuracy(num_labels, annotated, seed, test, **options) for seed in range(3)) / 3

    annotated_16 = mean_accuracy(16, annotated=True)
    plain_16 = mean_accuracy(16, annotated=False)
    plain_32 = mean_accuracy(32, annotated=False)
    assert annotated_16 >= TARGET > plain_16, (annotated_16, plain_16)
    assert plain_32 >= TARGET  # the plain loss needs twice the labels to get there


def test_contribution_marks_beat_twice_the_plain_labels():
    """explanation="contribution": marks act on the per-step reward the Bradley-Terry sum compares."""
    test = make_pairs(1000, torch.Generator().manual_seed(999))
    contribution_16 = (
        sum(
            held_out_accuracy(16, True, seed, test, explanation="contribution", structural_coef=0.0)
            for seed in range(3)
        )
        / 3
    )
    plain_32 = sum(held_out_accuracy(32, False, seed, test) for seed in range(3)) / 3
    assert contribution_16 >= 0.75 > plain_32, (contribution_16, plain_32)
