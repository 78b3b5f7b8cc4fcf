"""The loss and the preference buffer held to TorchRL's conventions: losses reset their networks with
``reset_parameters_recursive()`` and take keyword tensors (the ``*_notensordict`` tests of TorchRL's
objectives); buffers take one item with ``add`` as they take a batch with ``extend``."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from conftest import make_queries
from test_preference_buffer import BAD_INPUTS, _bad, _equal
from torchrl_annopref import AnnotatedPreferenceLoss, PreferenceBuffer, RewardModelEnsemble, make_reward_optimizer

OBS, ACT = 4, 2


def ensemble(seed=0, **kwargs):
    return RewardModelEnsemble(OBS, ACT, num_cells=[16, 16], seed=seed, **kwargs)


def parameters(module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


# -- reset_parameters_recursive ------------------------------------------------------------------
def test_reset_parameters_recursive_redraws_every_member_differently_in_place():
    loss = AnnotatedPreferenceLoss(ensemble(seed=0))
    model = loss.reward_model
    held = list(model.parameters())
    before = parameters(model)
    loss.reset_parameters_recursive()
    after = parameters(model)
    assert list(model.parameters()) == held  # in place: an optimiser's references still train the model
    for old, new in zip(before, after):
        assert not torch.isclose(old, new).any()  # every entry drawn anew
        assert not torch.equal(new[0], new[1]) and not torch.equal(new[1], new[2])  # members differ
    # the drawn values follow nn.Linear's default: uniform in ±1/sqrt(fan_in) of each layer
    for w, b in zip(model.weights, model.biases):
        bound = 1 / w.shape[1] ** 0.5
        assert w.abs().max() <= bound and b.abs().max() <= bound
        assert w.abs().max() > 0.9 * bound  # spread over the whole interval, not a smaller one


def test_reset_parameters_recursive_is_reproducible_from_the_seed_and_leaves_the_global_rng():
    a, b = AnnotatedPreferenceLoss(ensemble(seed=3)), AnnotatedPreferenceLoss(ensemble(seed=3))
    state = torch.get_rng_state()
    a.reset_parameters_recursive()
    b.reset_parameters_recursive()
    assert torch.equal(torch.get_rng_state(), state)
    for p, q in zip(a.parameters(), b.parameters()):
        assert torch.equal(p, q)
    # the reset continues the seed's stream: it is the second draw of a generator seeded 3
    g = torch.Generator().manual_seed(3)
    for w, bias in zip(a.reward_model.weights, a.reward_model.biases):
        bound = 1 / w.shape[1] ** 0.5
        torch.empty(w.shape).uniform_(-bound, bound, generator=g)
        torch.empty(bias.shape).uniform_(-bound, bound, generator=g)
    for w, bias in zip(a.reward_model.weights, a.reward_model.biases):
        bound = 1 / w.shape[1] ** 0.5
        assert torch.equal(w, torch.empty(w.shape).uniform_(-bound, bound, generator=g))
        assert torch.equal(bias, torch.empty(bias.shape).uniform_(-bound, bound, generator=g))
    other = AnnotatedPreferenceLoss(ensemble(seed=4))
    other.reset_parameters_recursive()
    assert not torch.equal(other.reward_model.weights[0], a.reward_model.weights[0])


def test_reset_keeps_training_with_the_optimiser_and_the_device_and_dtype():
    loss = AnnotatedPreferenceLoss(ensemble(seed=0).double(), saliency="gradient")
    optimizer = make_reward_optimizer(loss)
    loss.reset_parameters_recursive()
    assert all(p.dtype == torch.float64 for p in loss.parameters())
    before = parameters(loss)
    queries = make_queries(4, obs_dim=OBS, act_dim=ACT).apply(lambda x: x.double() if x.is_floating_point() else x)
    sum(v for k, v in loss(queries).items() if k.startswith("loss_")).backward()
    optimizer.step()
    assert all(not torch.equal(p, q) for p, q in zip(before, loss.parameters()))


def test_reset_parameters_recursive_of_a_parameter_tensordict_in_place():
    model = ensemble(seed=0)
    params = TensorDict.from_module(model).clone()
    before = params.clone()
    own = parameters(model)
    out = model.reset_parameters_recursive(params)
    assert out is params
    assert all(not torch.equal(a, b) for a, b in zip(before.values(True, True), params.values(True, True)))
    assert all(torch.equal(a, b) for a, b in zip(own, model.parameters()))  # the module's own are untouched


# -- keyword call ----------------------------------------------------------------------------------
def flat_kwargs(loss, queries) -> dict:
    return {"_".join(key) if isinstance(key, tuple) else key: queries.get(key) for key in loss.in_keys}


@pytest.mark.parametrize(
    "kwargs",
    [
        {"saliency": "gradient"},
        {"explanation": "contribution", "structural_coef": 0.0},
        {"annotation_coef": 0.0, "structural_coef": 0.0},
    ],
)
def test_keyword_call_equals_the_tensordict_call(kwargs):
    queries = make_queries(6, obs_dim=OBS, act_dim=ACT)
    loss = AnnotatedPreferenceLoss(ensemble(), **kwargs)
    by_td = loss(queries)
    names = flat_kwargs(loss, queries)
    assert sorted(names) == sorted(
        [
            "segment_0_observation",
            "segment_0_action",
            "segment_0_explanation",
            "segment_1_observation",
            "segment_1_action",
            "segment_1_explanation",
            "annotated",
            "preference",
        ]
    )
    by_kwargs = loss(**names)
    assert isinstance(by_kwargs, tuple) and len(by_kwargs) == len(loss.out_keys)
    for key, value in zip(loss.out_keys, by_kwargs):
        torch.testing.assert_close(value, by_td[key], equal_nan=True, rtol=0, atol=0)
    # and the gradients are the same
    grads = []
    for out in (loss(queries)["loss_preference"] + loss(queries)["loss_annotation"], by_kwargs[0] + by_kwargs[1]):
        grads.append(torch.autograd.grad(out, list(loss.parameters()), allow_unused=True))
    for a, b in zip(*grads):
        assert (a is None and b is None) or torch.allclose(a, b, rtol=1e-5, atol=1e-7)


def test_keyword_call_follows_set_keys_and_select_out_keys():
    queries = make_queries(5, obs_dim=OBS, act_dim=ACT)
    loss = AnnotatedPreferenceLoss(ensemble(), saliency="gradient")
    loss.set_keys(preference="label", segment_0="left")
    renamed = queries.rename_key_("preference", "label").rename_key_("segment_0", "left")
    loss.select_out_keys("loss_preference", "preference_accuracy")
    names = flat_kwargs(loss, renamed)
    assert "label" in names and "left_observation" in names
    out = loss(**names)
    assert len(out) == 2
    by_td = loss(renamed)
    torch.testing.assert_close(out[0], by_td["loss_preference"])
    torch.testing.assert_close(out[1], by_td["preference_accuracy"])


def test_keyword_call_missing_an_entry_is_named():
    queries = make_queries(3, obs_dim=OBS, act_dim=ACT)
    loss = AnnotatedPreferenceLoss(ensemble())
    names = flat_kwargs(loss, queries)
    del names["segment_1_action"]
    with pytest.raises(KeyError, match=r"AnnotatedPreferenceLoss reads .*segment_1.*action.*, which the batch lacks"):
        loss(**names)


# -- PreferenceBuffer.add --------------------------------------------------------------------------
def test_add_stores_one_query_as_extend_does(tmp_path):
    queries = make_queries(3)
    one_by_one = PreferenceBuffer(5, path=tmp_path / "a")
    assert [one_by_one.add(queries[i], query_id=f"q{i}") for i in range(3)] == [0, 1, 2]
    batched = PreferenceBuffer(5)
    batched.extend(queries, query_ids=["q0", "q1", "q2"])
    assert _equal(one_by_one[:], batched[:]) and one_by_one.query_ids == batched.query_ids
    # durable: on disk when add returns
    reloaded = PreferenceBuffer(5, path=tmp_path / "a")
    assert _equal(reloaded[:], queries) and reloaded.query_ids == ["q0", "q1", "q2"]


@pytest.mark.parametrize("mutate, error, message", BAD_INPUTS)
def test_add_refuses_what_extend_refuses_and_changes_nothing(tmp_path, mutate, error, message):
    # Each row of a malformed batch, given to add, meets the same outcome as extend of that row
    # alone (the same error and message, or stored alike), and a refusal changes nothing.
    bad = _bad(mutate)
    refused = 0
    for i in range(bad.shape[0]):
        outcomes = []
        for write in ("extend", "add"):
            buf = PreferenceBuffer(10, path=tmp_path / f"{write}{i}")
            good = make_queries(2, seed=5)
            buf.extend(good)
            try:
                getattr(buf, write)(bad[i : i + 1] if write == "extend" else bad[i])
                outcomes.append(None)
            except (ValueError, TypeError, KeyError) as err:
                outcomes.append((type(err), str(err)))
                assert len(buf) == 2 and _equal(buf[:], good)
                assert _equal(PreferenceBuffer.load(tmp_path / f"{write}{i}")[:], good)
        assert outcomes[0] == outcomes[1]
        refused += outcomes[1] is not None
        if outcomes[1] is not None:
            assert outcomes[1][0] is error
    assert refused >= 1


def test_add_refuses_a_batch_a_repeated_id_and_a_full_buffer():
    buf = PreferenceBuffer(2)
    with pytest.raises(ValueError) as raised:
        buf.add(make_queries(2))
    assert str(raised.value) == (
        "add takes one query, batch_size [], got batch_size (2,); store a batch [N] of queries with extend."
    )
    with pytest.raises(TypeError, match="query must be a TensorDict, got dict"):
        buf.add({"preference": torch.tensor(1.0)})
    buf.add(make_queries(1)[0], query_id="q")
    with pytest.raises(ValueError, match=r"\['q'\] are already stored"):
        buf.add(make_queries(1, seed=1)[0], query_id="q")
    with pytest.raises(TypeError, match="non-empty strings"):
        buf.add(make_queries(1, seed=1)[0], query_id="")
    buf.add(make_queries(1, seed=2)[0])
    with pytest.raises(ValueError, match="full: 2 of 2 queries stored, cannot add 1 more"):
        buf.add(make_queries(1, seed=3)[0])
    assert len(buf) == 2 and buf.query_ids == ["q", None]
