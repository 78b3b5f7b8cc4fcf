import pytest
import torch

from conftest import make_queries
from torchrl_annopref import PreferenceBuffer


def _equal(a, b):
    return a.batch_size == b.batch_size and set(a.keys(True, True)) == set(b.keys(True, True)) and all(
        torch.equal(a[k], b[k]) for k in a.keys(True, True)
    )


def test_extend_len_capacity_and_reads():
    buf = PreferenceBuffer(10)
    q = make_queries(4, env_reward=True)
    assert buf.extend(q).tolist() == [0, 1, 2, 3]
    assert len(buf) == 4 and buf.capacity == 10 and buf.segment_length == 6
    assert _equal(buf[:], q)
    assert buf.extend(make_queries(3, seed=1, env_reward=True)).tolist() == [4, 5, 6]
    sample = buf.sample(5, generator=torch.Generator().manual_seed(0))
    assert sample.batch_size == (5,)
    epoch = list(buf.iterate(3, generator=torch.Generator().manual_seed(0)))
    assert [len(b) for b in epoch] == [3, 3, 1]
    seen = torch.cat([b["segment_0", "observation"][:, 0, 0] for b in epoch])
    assert torch.equal(seen.sort().values, buf[:]["segment_0", "observation"][:, 0, 0].sort().values)


def test_queries_without_explanations_are_not_annotated():
    buf = PreferenceBuffer(5)
    q = make_queries(2).exclude(("segment_0", "explanation"), ("segment_1", "explanation"), "annotated")
    buf.extend(q)
    stored = buf[:]
    assert not stored["annotated"].any()
    assert stored["segment_0", "explanation"].dtype == torch.bool and not stored["segment_0", "explanation"].any()
    q2 = make_queries(2).exclude("annotated")
    buf.extend(q2)
    assert buf[:]["annotated"].tolist() == [False, False, True, True]
    assert buf.num_annotated == 2


def test_save_load_round_trip_is_exact(tmp_path):
    buf = PreferenceBuffer(20)
    buf.extend(make_queries(7, env_reward=True))
    buf.save(tmp_path / "prefs")
    loaded = PreferenceBuffer.load(tmp_path / "prefs")
    assert len(loaded) == 7 and loaded.capacity == 20
    assert _equal(loaded[:], buf[:])
    loaded.extend(make_queries(2, seed=3, env_reward=True))  # the schema came back too
    with pytest.raises(ValueError, match="schema"):
        loaded.extend(make_queries(2, T=5, env_reward=True))


def test_durable_buffer_survives_a_restart(tmp_path):
    path = tmp_path / "labels"
    buf = PreferenceBuffer(10, path=path)
    q = make_queries(3)
    buf.extend(q)
    del buf
    again = PreferenceBuffer(10, path=path)  # e.g. after the process was killed
    assert _equal(again[:], q)
    again.extend(make_queries(1, seed=9))
    assert len(PreferenceBuffer.load(path)) == 4
    with pytest.raises(ValueError, match="capacity 10"):
        PreferenceBuffer(50, path=path)


def _bad(mutate):
    q = make_queries(3)
    mutate(q)
    return q


BAD_INPUTS = [
    (lambda q: q.set(("segment_0", "explanation"), torch.zeros(3, 5, dtype=torch.bool)), ValueError, r"explanation.*\[N, T\] = \[3, 6\]"),
    (lambda q: q.set(("segment_1", "explanation"), torch.zeros(3, 6)), TypeError, "bool mask"),
    (lambda q: q.set("preference", torch.tensor([0.0, 0.3, 1.0])), ValueError, r"'preference' must be 0, 0.5 or 1.*0.3"),
    (lambda q: q.set("preference", torch.tensor([0, 1, 1])), TypeError, "'preference' must be a floating-point"),
    (lambda q: q["segment_0", "observation"].__setitem__((0, 0, 0), float("nan")), ValueError, r"'segment_0', 'observation'.*NaN or inf"),
    (lambda q: q["segment_1", "action"].__setitem__((1, 2, 0), float("inf")), ValueError, r"'segment_1', 'action'.*NaN or inf"),
    (lambda q: q.set(("segment_0", "observation"), torch.zeros(3, 6, 4, dtype=torch.int64)), TypeError, "floating-point"),
    (lambda q: q.set(("segment_1", "observation"), torch.zeros(3, 6, 5)), ValueError, "same \\(T, obs_dim, act_dim\\)"),
    (lambda q: q.set(("segment_0", "action"), torch.zeros(3, 5, 2)), ValueError, "6 steps but action has 5"),
    (lambda q: q.del_(("segment_1", "action")), KeyError, "segment_1', 'action"),
    (lambda q: q.set("annotated", torch.ones(3)), TypeError, "'annotated' must be a bool"),
]


@pytest.mark.parametrize("mutate, error, message", BAD_INPUTS)
def test_malformed_input_is_refused_and_nothing_changes(tmp_path, mutate, error, message):
    buf = PreferenceBuffer(10, path=tmp_path / "b")
    good = make_queries(2, seed=5)
    buf.extend(good)
    with pytest.raises(error, match=message):
        buf.extend(_bad(mutate))
    assert len(buf) == 2 and _equal(buf[:], good)
    assert _equal(PreferenceBuffer.load(tmp_path / "b")[:], good)


def test_wrong_dimensions_and_types():
    buf = PreferenceBuffer(10)
    with pytest.raises(TypeError, match="TensorDict"):
        buf.extend({"preference": torch.zeros(2)})
    with pytest.raises(ValueError, match="one batch dimension"):
        buf.extend(make_queries(4).reshape(2, 2))
    q = make_queries(2)
    q["segment_0", "observation"] = torch.zeros(2, 6)
    q["segment_1", "observation"] = torch.zeros(2, 6)
    with pytest.raises(ValueError, match=r"must be \[N, T, observation_dim\]"):
        buf.extend(q)
    assert len(buf) == 0


def test_full_buffer_refuses_instead_of_overwriting():
    buf = PreferenceBuffer(4)
    buf.extend(make_queries(3))
    before = buf[:]
    with pytest.raises(ValueError, match="full: 3 of 4"):
        buf.extend(make_queries(2, seed=1))
    assert _equal(buf[:], before)
    with pytest.raises(ValueError, match="capacity"):
        PreferenceBuffer(0)


def test_empty_buffer_sampling_is_an_error():
    with pytest.raises(RuntimeError, match="empty"):
        PreferenceBuffer(3).sample(2)


def test_sample_draws_every_row_uniformly():
    """Row counts over many draws against the uniform distribution (a sampler stuck on one row would fail)."""
    buffer = PreferenceBuffer(10)
    queries = make_queries(10)
    buffer.extend(queries)
    draws = buffer.sample(5000, generator=torch.Generator().manual_seed(0))
    rows = [int(torch.nonzero((queries["segment_0", "observation"] == obs).all(-1).all(-1))[0])
            for obs in draws["segment_0", "observation"][:5000]]
    counts = torch.bincount(torch.tensor(rows), minlength=10)
    assert counts.min() > 400 and counts.max() < 600  # 500 expected per row; 4+ sigma away otherwise
