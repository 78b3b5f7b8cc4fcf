import math

import pytest
import torch

from conftest import make_queries
from torchrl_annopref import AnnotatedPreferenceLoss, RewardModelEnsemble

OBS, ACT, T = 4, 2, 6


@pytest.fixture
def ens():
    return RewardModelEnsemble(OBS, ACT, num_cells=[16, 16], activation="tanh", seed=0)


def _segments(batch):
    obs = torch.stack([batch["segment_0", "observation"], batch["segment_1", "observation"]], 1)
    act = torch.stack([batch["segment_0", "action"], batch["segment_1", "action"]], 1)
    return torch.cat([obs, act], -1)  # [N, 2, T, D]


def _member_returns(ens, batch):
    x = _segments(batch)
    return [ens.member_module(m)(x).squeeze(-1).sum(-1) for m in range(ens.num_members)]  # E x [N, 2]


def _member_saliency(ens, batch):
    """ξ with plain gradients, per member, by autograd on an independent copy."""
    x = _segments(batch).requires_grad_(True)
    out = []
    for m in range(ens.num_members):
        (g,) = torch.autograd.grad(ens.member_module(m)(x).sum(), x)
        out.append(g.abs().sum(-1))  # [N, 2, T]
    return out


def _total(out):
    return sum(v for k, v in out.items() if k.startswith("loss_"))


def test_preference_loss_and_probability_by_hand(ens):
    batch = make_queries(5, T, OBS, ACT, seed=1)
    out = AnnotatedPreferenceLoss(ens, annotation_coef=0, structural_coef=0)(batch)
    expected, correct, decisive = 0.0, 0, 0
    for returns in _member_returns(ens, batch):
        for n in range(5):
            p = 1 / (1 + math.exp(-(returns[n, 1] - returns[n, 0]).item()))  # Bradley-Terry
            y = batch["preference"][n].item()
            expected += -(y * math.log(p) + (1 - y) * math.log(1 - p)) / (5 * 3)
            if y != 0.5:
                decisive += 1
                correct += (p > 0.5) == (y == 1.0)
    assert batch["preference"].eq(0.5).any()  # soft labels are in the batch
    assert out["loss_preference"].item() == pytest.approx(expected, rel=1e-5)
    assert out["preference_accuracy"].item() == pytest.approx(correct / decisive)


def test_soft_label_loss_is_minimal_at_equal_returns():
    ens = RewardModelEnsemble(OBS, ACT, num_cells=[4], output_activation="identity", seed=0)
    for w in ens.weights:
        torch.nn.init.zeros_(w.data)
    batch = make_queries(3, T, OBS, ACT)
    batch["preference"] = torch.full((3,), 0.5)
    out = AnnotatedPreferenceLoss(ens, annotation_coef=0, structural_coef=0)(batch)
    assert out["loss_preference"].item() == pytest.approx(math.log(2))
    assert math.isnan(out["preference_accuracy"].item())  # no decisive label


@pytest.mark.parametrize("logits, eps", [("raw", 0.2), ("standardized", 0.2), ("raw", 0.0), ("raw", 1.0)])
def test_annotation_and_structural_terms_equal_the_equations(ens, logits, eps):
    batch = make_queries(6, T, OBS, ACT, seed=2)
    batch["annotated"][:2] = False  # contribute to the preference term only
    a1, a2 = 0.25, 0.1  # label smoothing eps in [0, 1], both ends included
    loss = AnnotatedPreferenceLoss(
        ens, annotation_coef=a1, structural_coef=a2, label_smoothing=eps, saliency="gradient", logits=logits
    )
    out = loss(batch)
    ann = batch["annotated"]
    marks = torch.stack([batch["segment_0", "explanation"], batch["segment_1", "explanation"]], 1)[ann].float()
    target = marks * (1 - eps) + eps / 2
    n_ann = int(ann.sum())
    l_ann = l_struct = 0.0
    for xi in _member_saliency(ens, batch):
        xi = xi[ann]
        z = (
            xi
            if logits == "raw"
            else (xi - xi.mean(-1, keepdim=True)) / (xi.std(-1, keepdim=True, unbiased=False) + 1e-6)
        )
        bce = -(target * torch.log(torch.sigmoid(z)) + (1 - target) * torch.log(1 - torch.sigmoid(z)))
        l_ann += bce.sum() / (2 * n_ann) / 3
        l_struct += xi.abs().sum() / (2 * n_ann) / 3
    assert out["loss_annotation"].item() == pytest.approx(a1 * l_ann.item(), rel=1e-5)
    assert out["loss_structural"].item() == pytest.approx(a2 * l_struct.item(), rel=1e-5)


def test_zero_coefficients_give_exactly_the_pebble_loss_and_gradients(ens):
    batch = make_queries(6, T, OBS, ACT, seed=3)
    out = AnnotatedPreferenceLoss(ens, annotation_coef=0, structural_coef=0)(batch)
    assert set(out.keys()) == {"loss_preference", "loss_annotation", "loss_structural", "preference_accuracy"}
    assert out["loss_annotation"].item() == 0 and out["loss_structural"].item() == 0
    _total(out).backward()
    ours = [p.grad.clone() for p in ens.parameters()]
    ens.zero_grad()
    # PEBBLE's loss written out: BCE on the return difference, averaged over pairs and members
    returns = ens.member_rewards(_segments(batch)[..., :OBS], _segments(batch)[..., OBS:]).sum(-1)
    pebble = torch.nn.functional.binary_cross_entropy_with_logits(
        returns[..., 1] - returns[..., 0], batch["preference"].expand(3, -1)
    )
    assert torch.equal(out["loss_preference"], pebble)
    pebble.backward()
    for a, b in zip(ours, ens.parameters()):
        assert torch.equal(a, b.grad)


def test_unannotated_queries_only_enter_the_preference_term(ens):
    batch = make_queries(6, T, OBS, ACT, seed=4)
    loss = AnnotatedPreferenceLoss(ens, saliency="gradient")
    batch["annotated"][3:] = False
    full = loss(batch)
    subset = loss(batch[:3])
    for key in ("loss_annotation", "loss_structural"):
        assert full[key].item() == pytest.approx(subset[key].item(), rel=1e-6)
    batch["annotated"][:] = False
    none = loss(batch)
    assert none["loss_annotation"].item() == 0 and none["loss_structural"].item() == 0
    assert none["loss_preference"].item() == pytest.approx(full["loss_preference"].item())


def test_gradients_reach_every_member_and_differ(ens):
    batch = make_queries(6, T, OBS, ACT, seed=5)
    out = AnnotatedPreferenceLoss(ens, smoothgrad_samples=4)(batch)
    _total(out).backward()
    for p in ens.parameters():
        assert p.grad is not None
        per_member = p.grad.flatten(1)
        assert (per_member.abs().sum(1) > 0).all()
        assert not torch.allclose(per_member[0], per_member[1])


def test_annotation_gradient_matches_double_backward(ens):
    """The loss trains through the saliency: compare with create_graph autograd on a copy."""
    batch = make_queries(4, T, OBS, ACT, seed=6)
    loss = AnnotatedPreferenceLoss(ens, annotation_coef=1.0, structural_coef=0.5, saliency="gradient")
    out = loss(batch)
    (out["loss_annotation"] + out["loss_structural"]).backward()
    x = _segments(batch).requires_grad_(True)
    target = torch.stack([batch["segment_0", "explanation"], batch["segment_1", "explanation"]], 1).float() * 0.9 + 0.05
    for m in range(3):
        member = ens.member_module(m)
        (g,) = torch.autograd.grad(member(x).sum(), x, create_graph=True)
        xi = g.abs().sum(-1)
        term = torch.nn.functional.binary_cross_entropy_with_logits(xi, target, reduction="none").sum(-1).mean()
        term = (1.0 * term + 0.5 * xi.sum(-1).mean()) / 3
        (expected,) = torch.autograd.grad(term, member[0].weight)
        torch.testing.assert_close(ens.weights[0].grad[m], expected.T)


def test_set_keys_reads_renamed_entries(ens):
    batch = make_queries(4, T, OBS, ACT, seed=7)
    renamed = batch.clone().rename_key_("preference", "label").rename_key_("segment_0", "left")
    reference = AnnotatedPreferenceLoss(ens, saliency="gradient")(batch)
    loss = AnnotatedPreferenceLoss(ens, saliency="gradient")
    loss.set_keys(preference="label", segment_0="left")
    assert ("left", "observation") in loss.in_keys and "label" in loss.in_keys
    out = loss(renamed)
    for key in reference.keys():
        torch.testing.assert_close(out[key], reference[key])
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(reward="r")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"saliency": "lime"}, "saliency='lime'"),
        ({"logits": "softmax"}, "logits='softmax'"),
        ({"annotation_coef": -1}, "annotation_coef"),
        ({"label_smoothing": 2}, "label_smoothing"),
    ],
)
def test_bad_options(ens, kwargs, message):
    with pytest.raises(ValueError, match=message):
        AnnotatedPreferenceLoss(ens, **kwargs)


def test_structural_scope_all_covers_unannotated_pairs(ens):
    """The structural-only control: no marks asked, the sparsity term on every pair."""
    batch = make_queries(5, T, OBS, ACT, seed=8, annotated=False)
    control = AnnotatedPreferenceLoss(ens, annotation_coef=0.0, structural_scope="all", saliency="gradient")
    out = control(batch)
    expected = sum(xi.sum() / (2 * 5) for xi in _member_saliency(ens, batch)) / 3
    assert out["loss_structural"].item() == pytest.approx(0.1 * expected.item(), rel=1e-5)
    assert out["loss_annotation"].item() == 0
    # the default scope ignores unannotated pairs
    assert AnnotatedPreferenceLoss(ens, saliency="gradient")(batch)["loss_structural"].item() == 0
    with pytest.raises(ValueError, match="structural_scope='some'"):
        AnnotatedPreferenceLoss(ens, structural_scope="some")


def test_contribution_variant_equals_its_equation(ens):
    batch = make_queries(6, T, OBS, ACT, seed=9)
    batch["annotated"][0] = False
    eps = 0.1
    loss = AnnotatedPreferenceLoss(ens, explanation="contribution", structural_coef=0.0, label_smoothing=eps)
    out = loss(batch)
    assert "saliency_mean" not in out.keys()  # no input gradients needed
    x = _segments(batch)
    expected = 0.0
    for m in range(3):
        r = ens.member_module(m)(x).squeeze(-1)  # [N, 2, T]
        for n in range(1, 6):
            y = batch["preference"][n].item()
            centred = r[n] - r[n].mean()
            for i in range(2):
                seg = f"segment_{i}"
                if y == 0.5:
                    c = centred[i].abs()
                else:
                    preferred = (y == 1.0) == (i == 1)
                    c = centred[i] if preferred else -centred[i]
                z = (c - c.mean()) / (c.std(unbiased=False) + 1e-6)
                e = batch[seg, "explanation"][n].float() * (1 - eps) + eps / 2
                bce = -(e * torch.log(torch.sigmoid(z)) + (1 - e) * torch.log(1 - torch.sigmoid(z)))
                expected += bce.sum().item() / (3 * 5 * 2)
    assert out["loss_annotation"].item() == pytest.approx(0.25 * expected, rel=1e-5)
    with pytest.raises(ValueError, match="explanation='gradcam'"):
        AnnotatedPreferenceLoss(ens, explanation="gradcam")


@pytest.mark.parametrize(
    "scope, structural_coef, scale",
    [("annotated", 0.1, 1.0), ("all", 0.1, 1.0), ("all", 0.0, 1.0), ("annotated", 0.1, 1e-3)],
    ids=["annotated", "all", "all-without-structural-term", "tiny-saliency"],
)
def test_saliency_diagnostics_equal_their_definitions(ens, scope, structural_coef, scale):
    """saliency_mean is the mean ξ_t and saliency_marked_share the share of Σ ξ on marked steps, over the
    pairs the saliency terms cover (recomputed from an independent autograd saliency). The scope "all"
    widens the structural term only, so without one the annotated pairs are covered; the share does not
    depend on the saliency's scale."""
    with torch.no_grad():
        ens.weights[-1].mul_(scale)
    batch = make_queries(6, T, OBS, ACT, seed=10)
    batch["annotated"][:2] = False
    for seg in ("segment_0", "segment_1"):
        batch[seg, "explanation"][:2] = False  # as stored: unannotated pairs carry no marks
    loss = AnnotatedPreferenceLoss(ens, saliency="gradient", structural_scope=scope, structural_coef=structural_coef)
    out = loss(batch)
    covered = batch["annotated"] if scope == "annotated" or structural_coef == 0 else torch.ones(6, dtype=torch.bool)
    xi = torch.stack(_member_saliency(ens, batch))[:, covered]  # [E, N_covered, 2, T]
    marks = torch.stack([batch["segment_0", "explanation"], batch["segment_1", "explanation"]], 1)[covered]
    share = sum(xi[m][marks].sum() for m in range(3)) / xi.sum()
    assert 0.05 < share.item() < 0.95  # marked and unmarked steps both carry saliency
    assert out["saliency_mean"].item() == pytest.approx(xi.mean().item(), rel=1e-5)
    assert out["saliency_marked_share"].item() == pytest.approx(share.item(), rel=1e-5)
    assert not out["saliency_mean"].requires_grad and not out["saliency_marked_share"].requires_grad


def test_saliency_settings_and_generator_reach_the_saliency_map(ens):
    from torchrl_annopref.saliency import integrated_gradients_saliency, smoothgrad_saliency

    batch = make_queries(3, T, OBS, ACT, seed=11)
    x = _segments(batch)
    obs, act = x[..., :OBS], x[..., OBS:]
    # the paper's defaults: SmoothGrad with K = 16 and noise 0.01, drawn from the loss's generator
    loss = AnnotatedPreferenceLoss(ens, generator=torch.Generator().manual_seed(3))
    expected = smoothgrad_saliency(ens, obs, act, samples=16, noise=0.01, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(loss.saliency_map(obs, act), expected)
    loss = AnnotatedPreferenceLoss(
        ens, smoothgrad_samples=2, smoothgrad_noise=0.5, generator=torch.Generator().manual_seed(3)
    )
    expected = smoothgrad_saliency(ens, obs, act, samples=2, noise=0.5, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(loss.saliency_map(obs, act), expected)
    for kwargs, steps in (({}, 32), ({"ig_steps": 3}, 3)):
        loss = AnnotatedPreferenceLoss(ens, saliency="integrated_gradients", **kwargs)
        assert torch.equal(loss.saliency_map(obs, act), integrated_gradients_saliency(ens, obs, act, steps=steps))


def test_accuracy_counts_members_that_order_the_decisive_pairs_like_the_label():
    # A one-member ensemble whose reward is the first observation feature: it orders pairs by that sum.
    ens = RewardModelEnsemble(
        OBS, ACT, num_members=1, num_cells=[1], activation="identity", output_activation="identity"
    )
    with torch.no_grad():
        for p in ens.parameters():
            p.zero_()
        ens.weights[0][0, 0, 0] = 1.0
        ens.weights[1][0, 0, 0] = 1.0
    batch = make_queries(8, T, OBS, ACT, seed=12)
    gap = batch["segment_1", "observation"][..., 0].sum(-1) - batch["segment_0", "observation"][..., 0].sum(-1)
    soft = torch.tensor([0.3, 0.8, 0.5, 0.5, 1.0, 0.0, 0.6, 0.4])  # soft labels are decisive, 0.5 is not
    batch["preference"] = torch.where(gap > 0, soft.clamp_min(0.5), soft.clamp_max(0.5))
    loss = AnnotatedPreferenceLoss(ens, annotation_coef=0, structural_coef=0)
    agree = loss(batch)["preference_accuracy"].item()
    batch["preference"] = 1 - batch["preference"]
    disagree = loss(batch)["preference_accuracy"].item()
    assert (agree, disagree) == (1.0, 0.0)
    # a member with no preference (P = 0.5 exactly) counts as choosing segment_0
    with torch.no_grad():
        ens.weights[1].zero_()
    batch["preference"] = torch.tensor([0.0, 1.0, 1.0, 0.5, 0.5, 0.5, 0.5, 0.5])
    assert loss(batch)["preference_accuracy"].item() == pytest.approx(1 / 3)


def test_integer_labels_and_double_precision():
    batch = make_queries(5, T, OBS, ACT, seed=13)
    ens = RewardModelEnsemble(OBS, ACT, num_cells=[8], activation="tanh", seed=1)
    loss = AnnotatedPreferenceLoss(ens, saliency="gradient")
    reference = loss(batch)
    hard = batch.clone()
    hard["preference"] = (batch["preference"] > 0.5).long()  # labels stored as ints: cast, not refused
    expected = loss(batch.clone().set("preference", hard["preference"].float()))
    torch.testing.assert_close(loss(hard), expected)
    # a float64 ensemble on float64 queries computes every term in float64
    double = AnnotatedPreferenceLoss(ens.double(), saliency="gradient")(
        batch.apply(lambda t: t.double() if t.is_floating_point() else t)
    )
    for key, value in double.items():
        assert value.dtype == (torch.float32 if key == "preference_accuracy" else torch.float64), key
        torch.testing.assert_close(value.float(), reference[key], rtol=1e-4, atol=1e-6)


def test_bad_coefficients_are_named_exactly(ens):
    for name in ("annotation_coef", "structural_coef"):
        with pytest.raises(ValueError, match=rf"^{name} must be >= 0, got -1\.$"):
            AnnotatedPreferenceLoss(ens, **{name: -1})
    with pytest.raises(ValueError, match=r"^label_smoothing must be in \[0, 1\], got 1\.5\.$"):
        AnnotatedPreferenceLoss(ens, label_smoothing=1.5)


def test_contribution_mode_with_a_structural_term_keeps_the_contribution_marks(ens):
    """The structural term needs saliency; the annotation term still reads the marks against the rewards."""
    batch = make_queries(6, T, OBS, ACT, seed=14)
    only = AnnotatedPreferenceLoss(ens, explanation="contribution", structural_coef=0.0)(batch)
    both = AnnotatedPreferenceLoss(ens, explanation="contribution", structural_coef=0.1, saliency="gradient")(batch)
    assert both["loss_annotation"].item() == pytest.approx(only["loss_annotation"].item(), rel=1e-6)
    expected = sum(xi.sum() / (2 * 6) for xi in _member_saliency(ens, batch)) / 3
    assert both["loss_structural"].item() == pytest.approx(0.1 * expected.item(), rel=1e-5)


def test_contribution_signs_follow_soft_labels(ens):
    """A soft label below 0.5 prefers segment_0: its steps are signed towards it, like a hard 0."""
    batch = make_queries(4, T, OBS, ACT, seed=15)
    loss = AnnotatedPreferenceLoss(ens, explanation="contribution", structural_coef=0.0)
    soft, hard = batch.clone(), batch.clone()
    soft["preference"] = torch.tensor([0.4, 0.6, 0.45, 0.9])
    hard["preference"] = torch.tensor([0.0, 1.0, 0.0, 1.0])
    assert loss(soft)["loss_annotation"].item() == pytest.approx(loss(hard)["loss_annotation"].item(), rel=1e-4)


# -- keys, batch shapes, devices ------------------------------------------------------


def test_in_keys_follow_set_keys_and_refuse_a_direct_assignment(ens):
    loss = AnnotatedPreferenceLoss(ens)
    assert loss.in_keys == [
        ("segment_0", "observation"),
        ("segment_0", "action"),
        ("segment_0", "explanation"),
        ("segment_1", "observation"),
        ("segment_1", "action"),
        ("segment_1", "explanation"),
        "annotated",
        "preference",
    ]
    loss.set_keys(segment_1=("pair", "right"), explanation="marks")
    assert ("pair", "right", "marks") in loss.in_keys and ("segment_0", "marks") in loss.in_keys
    with pytest.raises(AttributeError, match=r"in_keys is derived from its tensor keys .* set_keys\(segment_0=\.\.\."):
        loss.in_keys = ["preference"]
    assert "annotated" in loss.in_keys  # unchanged


@pytest.mark.parametrize(
    "kwargs, saliency",
    [
        ({"annotation_coef": 0, "structural_coef": 0}, False),
        ({"explanation": "contribution", "structural_coef": 0}, False),
        ({"explanation": "contribution"}, True),
        ({}, True),
        ({"structural_coef": 0}, True),
        ({"annotation_coef": 0, "structural_scope": "all"}, True),
    ],
)
@pytest.mark.parametrize("annotated", [True, False])
def test_out_keys_are_the_keys_of_every_output(ens, kwargs, saliency, annotated):
    """The saliency diagnostics are listed whenever the options compute saliency, and written for every
    batch then: NaN for a batch with no pair the saliency terms cover."""
    loss = AnnotatedPreferenceLoss(ens, saliency="gradient", **kwargs)
    out = loss(make_queries(4, T, OBS, ACT, seed=16, annotated=annotated))
    assert sorted(out.keys()) == sorted(loss.out_keys)
    assert ("saliency_mean" in loss.out_keys) == saliency
    covered = annotated or kwargs.get("structural_scope") == "all"
    if saliency:
        assert math.isnan(out["saliency_mean"].item()) == (not covered)
        assert math.isnan(out["saliency_marked_share"].item()) == (not covered)


def test_select_out_keys_filters_the_output(ens):
    loss = AnnotatedPreferenceLoss(ens, saliency="gradient").select_out_keys("loss_preference", "saliency_mean")
    assert list(loss(make_queries(4, T, OBS, ACT, seed=17)).keys()) == ["loss_preference", "saliency_mean"]


@pytest.mark.parametrize("kwargs", [{"structural_scope": "all"}, {"explanation": "contribution"}])
def test_a_batch_of_any_shape_gives_the_loss_of_its_flattening(ens, kwargs):
    batch = make_queries(6, T, OBS, ACT, seed=18)
    batch["annotated"][1] = False
    loss = AnnotatedPreferenceLoss(ens, saliency="smoothgrad", smoothgrad_samples=4, **kwargs)
    results = []
    for shaped in (batch, batch.reshape(2, 3), batch.reshape(3, 1, 2)):
        loss.generator = torch.Generator().manual_seed(0)
        ens.zero_grad()
        out = loss(shaped)
        _total(out).backward()
        results.append((out, [p.grad.clone() for p in ens.parameters()]))
    (flat, flat_grads), *others = results
    for out, grads in others:
        for key in flat.keys():
            torch.testing.assert_close(out[key], flat[key], rtol=0, atol=0)
        for a, b in zip(grads, flat_grads):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    # a single query (batch size []) is a batch of one
    single = loss(batch[0])
    torch.testing.assert_close(single["loss_preference"], loss(batch[:1])["loss_preference"])


@pytest.mark.parametrize("key", ["preference", "annotated"])
def test_a_per_query_entry_of_the_wrong_shape_is_refused_by_name(ens, key):
    batch = make_queries(4, T, OBS, ACT, seed=19)
    batch = batch.set(key, batch[key][:, None]) if key == "annotated" else batch.set(key, batch[key].expand(2, 4).T)
    with pytest.raises(
        ValueError,
        match=rf"^'{key}' must hold one value per query, shape \[\*B\] = \[4\] "
        rf"\(the batch size\), got \[4, (1|2)\]",
    ):
        AnnotatedPreferenceLoss(ens)(batch)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a second device")
def test_a_batch_on_another_device_is_moved_to_the_ensembles(ens):
    batch = make_queries(4, T, OBS, ACT, seed=20)
    loss = AnnotatedPreferenceLoss(ens, saliency="gradient")
    reference = loss(batch)
    ens.cuda()
    for data in (batch, batch.cuda()):
        out = loss(data)
        for key in reference.keys():
            assert out[key].device.type == "cuda", key
            torch.testing.assert_close(out[key].cpu(), reference[key], rtol=1e-5, atol=1e-6)
    loss.reward_model.cpu()
    assert loss(batch.cuda())["loss_preference"].device.type == "cpu"


def test_a_batch_without_an_entry_is_refused_with_the_whole_message():
    import re

    ens = RewardModelEnsemble(3, 2, num_members=2, num_cells=8, depth=1, seed=0)
    loss = AnnotatedPreferenceLoss(ens, saliency="gradient")
    queries = make_queries(4, 5, 3, 2).exclude(("segment_1", "action"))
    have = sorted(map(str, queries.keys(True, True)))
    expected = (
        f"AnnotatedPreferenceLoss reads ('segment_1', 'action'), which the batch lacks (it has {have}); "
        "name the entries with keys=PreferenceKeys(...) or set_keys(...)."
    )
    assert "('segment_0', 'action')" in have and "segment_0" not in have  # leaves, nested: the listing's content
    with pytest.raises(KeyError, match="^" + re.escape(repr(expected)) + "$"):
        loss(queries)
