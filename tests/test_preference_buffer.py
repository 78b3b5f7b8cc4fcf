import functools
import hashlib
import io
import json
import re
import shutil
import tempfile
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torchrl.data import LazyTensorStorage, ReplayBuffer

from conftest import make_queries
from torchrl_annopref import PreferenceBuffer, PreferenceKeys


def write_format_1(path: Path, queries, capacity: int) -> None:
    """A store as format 1 wrote it: TorchRL's ReplayBuffer.dumps() layout beside a meta file without checksums."""
    replay_buffer = ReplayBuffer(storage=LazyTensorStorage(capacity))
    replay_buffer.extend(queries)
    path.mkdir(parents=True)
    replay_buffer.dumps(path / "replay_buffer")
    T, obs_dim = queries["segment_0", "observation"].shape[1:]
    schema = {
        "segment_length": T,
        "observation_dim": obs_dim,
        "action_dim": queries["segment_0", "action"].shape[-1],
        "env_reward": ("segment_0", "env_reward") in queries.keys(True),
    }
    meta = {"format": 1, "capacity": capacity, "schema": schema, "length": len(queries)}
    (path / "preference_buffer.json").write_text(json.dumps(meta, indent=1))


def _equal(a, b):
    return (
        a.batch_size == b.batch_size
        and set(a.keys(True, True)) == set(b.keys(True, True))
        and all(torch.equal(a[k], b[k]) for k in a.keys(True, True))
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
    (
        lambda q: q.set(("segment_0", "explanation"), torch.zeros(3, 5, dtype=torch.bool)),
        ValueError,
        r"explanation.*\[N, T\] = \[3, 6\]",
    ),
    (lambda q: q.set(("segment_1", "explanation"), torch.zeros(3, 6)), TypeError, "bool mask"),
    (
        lambda q: q.set("preference", torch.tensor([0.0, 0.3, 1.0])),
        ValueError,
        r"'preference' must be 0, 0.5 or 1.*0.3",
    ),
    (lambda q: q.set("preference", torch.tensor([0, 1, 1])), TypeError, "'preference' must be a floating-point"),
    (
        lambda q: q["segment_0", "observation"].__setitem__((0, 0, 0), float("nan")),
        ValueError,
        r"'segment_0', 'observation'.*NaN or inf",
    ),
    (
        lambda q: q["segment_1", "action"].__setitem__((1, 2, 0), float("inf")),
        ValueError,
        r"'segment_1', 'action'.*NaN or inf",
    ),
    (
        lambda q: q.set(("segment_0", "observation"), torch.zeros(3, 6, 4, dtype=torch.int64)),
        TypeError,
        "floating-point",
    ),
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
    rows = [
        int(torch.nonzero((queries["segment_0", "observation"] == obs).all(-1).all(-1))[0])
        for obs in draws["segment_0", "observation"][:5000]
    ]
    counts = torch.bincount(torch.tensor(rows), minlength=10)
    assert counts.min() > 400 and counts.max() < 600  # 500 expected per row; 4+ sigma away otherwise


# -- the stored folder: ids, format 1, crashes, damage ------------------------------------------------
def snapshot(folder: Path) -> dict:
    """Every file under ``folder`` (and beside it, for format 1's copies) with its bytes."""
    return {str(p.relative_to(folder.parent)): p.read_bytes() for p in sorted(folder.parent.rglob("*")) if p.is_file()}


def test_query_ids_are_stored_with_their_rows_and_never_twice(tmp_path):
    buf = PreferenceBuffer(10, path=tmp_path / "b")
    buf.extend(make_queries(2), query_ids=["a", "b"])
    buf.extend(make_queries(1, seed=1))
    assert PreferenceBuffer(10, path=tmp_path / "b").query_ids == ["a", "b", None]
    before = snapshot(tmp_path / "b")
    for ids, error, message in [
        (["b", "c"], ValueError, r"\['b'\] are already stored"),
        (["c", "c"], ValueError, r"query_ids repeat \['c'\]"),
        (["c"], ValueError, r"one id per query \(2\), got 1"),
        (["c", 3], TypeError, "non-empty strings, got 3"),
        (["c", ""], TypeError, "non-empty strings, got ''"),
        ("cd", TypeError, "one string"),
    ]:
        with pytest.raises(error, match=message):
            buf.extend(make_queries(2, seed=2), query_ids=ids)
    assert len(buf) == 3 and snapshot(tmp_path / "b") == before


def test_a_format_1_store_is_read_and_upgraded_by_the_next_save(tmp_path):
    old = make_queries(5, env_reward=True)
    write_format_1(tmp_path / "labels", old, 10)
    buf = PreferenceBuffer(10, path=tmp_path / "labels")
    assert _equal(buf[:], old) and buf.query_ids == [None] * 5
    assert _equal(PreferenceBuffer.load(tmp_path / "labels")[:], old)
    new = make_queries(2, seed=1, env_reward=True)
    buf.extend(new, query_ids=["x", "y"])
    assert sorted(p.name for p in (tmp_path / "labels").iterdir()) == ["labels-00000001.pt", "preference_buffer.json"]
    assert json.loads((tmp_path / "labels" / "preference_buffer.json").read_text())["format"] == 2
    again = PreferenceBuffer(10, path=tmp_path / "labels")
    assert _equal(again[:], torch.cat([old, new])) and again.query_ids == [None] * 5 + ["x", "y"]


def test_a_format_1_save_killed_between_its_renames_is_recovered(tmp_path):
    # Format 1 saved by renaming PATH to .PATH.old, then its temporary copy to PATH: killed in between,
    # only .labels.old (complete) and the temporary folder are left.
    old = make_queries(4)
    write_format_1(tmp_path / ".labels.old", old, 10)
    write_format_1(tmp_path / ".labels.k3x_9qzt", make_queries(6, seed=1), 10)
    buf = PreferenceBuffer(10, path=tmp_path / "labels")
    assert _equal(buf[:], old)
    buf.extend(make_queries(1, seed=2))
    assert [p.name for p in tmp_path.iterdir()] == ["labels"]  # the old copies went once the new one was in place
    assert _equal(PreferenceBuffer(10, path=tmp_path / "labels")[:], torch.cat([old, make_queries(1, seed=2)]))


def test_a_failed_write_changes_nothing_on_disk_or_in_memory(tmp_path, monkeypatch):
    import torchrl_annopref.data._store as module  # the store format writes the files

    buf = PreferenceBuffer(10, path=tmp_path / "b")
    buf.extend(make_queries(2), query_ids=["a", "b"])
    before = snapshot(tmp_path / "b")

    def disk_full(path, data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(module, "write_file", disk_full)
    with pytest.raises(OSError, match="No space"):
        buf.extend(make_queries(2, seed=1), query_ids=["c", "d"])
    assert len(buf) == 2 and buf.query_ids == ["a", "b"] and snapshot(tmp_path / "b") == before
    monkeypatch.undo()
    buf.extend(make_queries(2, seed=1), query_ids=["c", "d"])  # and "c", "d" are not taken
    assert len(PreferenceBuffer(10, path=tmp_path / "b")) == 4


def test_save_refuses_a_folder_that_holds_something_else(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    buf = PreferenceBuffer(5)
    buf.extend(make_queries(1))
    with pytest.raises(
        ValueError,
        match=r"mine exists and holds no PreferenceBuffer \(preference_buffer.json is missing\): refusing to write over it; give another path\.$",
    ):
        buf.save(tmp_path / "mine")
    assert [p.name for p in (tmp_path / "mine").iterdir()] == ["notes.txt"]
    (tmp_path / "empty").mkdir()
    buf.save(tmp_path / "empty")  # an empty folder is no store yet
    assert _equal(PreferenceBuffer.load(tmp_path / "empty")[:], buf[:])
    assert len(PreferenceBuffer(5, path=tmp_path / "new")) == 0 and not (tmp_path / "new").exists()
    with pytest.raises(FileNotFoundError, match="no PreferenceBuffer at"):
        PreferenceBuffer.load(tmp_path / "new")


def _index(path: Path) -> dict:
    return json.loads((path / "preference_buffer.json").read_text())


def _rewrite_index(path: Path, meta: dict) -> None:
    """Writes ``meta`` with its own checksum recomputed as docs/label_store.md defines it."""
    content = {k: v for k, v in meta.items() if k != "meta_sha256"}
    meta = {
        **content,
        "meta_sha256": hashlib.sha256(json.dumps(content, sort_keys=True, separators=(",", ":")).encode()).hexdigest(),
    }
    (path / "preference_buffer.json").write_text(json.dumps(meta))


def _rewrite_data(path: Path, mutate) -> None:
    """Rewrites the data file with ``mutate(content)`` applied and the index's checksums made to match:
    damage that only the value checks can catch."""
    meta = _index(path)
    file = path / meta["data"]
    content = torch.load(file, weights_only=True)
    mutate(content)
    data = io.BytesIO()
    torch.save(content, data)
    file.write_bytes(data.getvalue())
    _rewrite_index(
        path, {**meta, "data_bytes": len(data.getvalue()), "data_sha256": hashlib.sha256(data.getvalue()).hexdigest()}
    )


def _data(path: Path) -> Path:
    return path / _index(path)["data"]


def _set_tensor(key, value):
    return lambda content: content["tensors"].__setitem__(key, value)


DAMAGED = [  # (what is damaged, how, the error's file, its message)
    (
        "index missing",
        lambda p: (p / "preference_buffer.json").unlink(),
        "preference_buffer.json",
        r"is missing, but .* holds \['labels-00000001.pt'\]: the store's index is gone",
    ),
    (
        "index not JSON",
        lambda p: (p / "preference_buffer.json").write_bytes(b'{"format": 2, "capac'),
        "preference_buffer.json",
        r"is not valid JSON \(Unterminated string",
    ),
    (
        "index random bytes",
        lambda p: (p / "preference_buffer.json").write_bytes(bytes(range(200, 256))),
        "preference_buffer.json",
        "is not valid JSON",
    ),
    (
        "index a list",
        lambda p: (p / "preference_buffer.json").write_text("[2]"),
        "preference_buffer.json",
        "holds a JSON list, not an object",
    ),
    (
        "index edited",
        lambda p: (p / "preference_buffer.json").write_text(json.dumps({**_index(p), "length": 2})),
        "preference_buffer.json",
        r"does not match its own sha256 \(meta_sha256\): it was changed after it was written\. The PreferenceBuffer",
    ),
    (
        "index of a newer format",
        lambda p: _rewrite_index(p, {**_index(p), "format": 3}),
        "preference_buffer.json",
        "has format 3; this version of torchrl-annopref reads formats 1 and 2",
    ),
    (
        "index lacks a key",
        lambda p: _rewrite_index(p, {k: v for k, v in _index(p).items() if k != "capacity"}),
        "preference_buffer.json",
        "lacks 'capacity'",
    ),
    (
        "index length over capacity",
        lambda p: _rewrite_index(p, {**_index(p), "length": 11}),
        "preference_buffer.json",
        "records length 11 and capacity 10",
    ),
    (
        "index names another file",
        lambda p: _rewrite_index(p, {**_index(p), "data": "../elsewhere.pt"}),
        "preference_buffer.json",
        r"names the data file '../elsewhere.pt' for 3 rows",
    ),
    (
        "data missing",
        lambda p: _data(p).unlink(),
        "labels-00000001.pt",
        r"is missing \(preference_buffer.json names it\)",
    ),
    (
        "data truncated to 0 bytes",
        lambda p: _data(p).write_bytes(b""),
        "labels-00000001.pt",
        r"is 0 bytes, preference_buffer.json records \d+ \(truncated or overwritten\)",
    ),
    (
        "data truncated to half",
        lambda p: _data(p).write_bytes(_data(p).read_bytes()[: _data(p).stat().st_size // 2]),
        "labels-00000001.pt",
        r"is \d+ bytes, preference_buffer.json records",
    ),
    (
        "data random bytes",
        lambda p: _data(p).write_bytes(
            torch.randint(
                256, (_data(p).stat().st_size,), generator=torch.Generator().manual_seed(0), dtype=torch.uint8
            )
            .numpy()
            .tobytes()
        ),
        "labels-00000001.pt",
        "does not match the sha256 in preference_buffer.json",
    ),
    (
        "data one bit flipped",
        lambda p: _data(p).write_bytes(bytes([b ^ (i == 700) for i, b in enumerate(_data(p).read_bytes())])),
        "labels-00000001.pt",
        "does not match the sha256",
    ),
    (
        "data not a torch file",
        lambda p: (
            _data(p).write_bytes(b"x" * 64),
            _rewrite_index(p, {**_index(p), "data_bytes": 64, "data_sha256": hashlib.sha256(b"x" * 64).hexdigest()}),
        ),
        "labels-00000001.pt",
        r"cannot be read by torch.load",
    ),
    (
        "preference 1e25",
        lambda p: _rewrite_data(p, _set_tensor("preference", torch.tensor([0.0, 1e25, 1.0]))),
        "labels-00000001.pt",
        r"holds values a PreferenceBuffer refuses: 'preference' must be 0, 0.5 or 1.*e\+24",
    ),
    (
        "observation inf",
        lambda p: _rewrite_data(
            p, lambda c: c["tensors"]["segment_1/observation"].__setitem__((2, 1, 0), float("inf"))
        ),
        "labels-00000001.pt",
        r"'segment_1', 'observation'.*NaN or inf",
    ),
    (
        "observation NaN",
        lambda p: _rewrite_data(
            p, lambda c: c["tensors"]["segment_0/observation"].__setitem__((0, 0, 0), float("nan"))
        ),
        "labels-00000001.pt",
        r"'segment_0', 'observation'.*NaN or inf",
    ),
    (
        "mask not bool",
        lambda p: _rewrite_data(p, _set_tensor("segment_0/explanation", torch.zeros(3, 6, dtype=torch.uint8))),
        "labels-00000001.pt",
        r"holds 'segment_0/explanation' as torch.uint8, expected torch.bool",
    ),
    (
        "preference float64",
        lambda p: _rewrite_data(p, _set_tensor("preference", torch.zeros(3, dtype=torch.float64))),
        "labels-00000001.pt",
        r"holds 'preference' as torch.float64, expected torch.float32",
    ),
    (
        "rows fewer than the index",
        lambda p: _rewrite_data(p, lambda c: c["tensors"].update({k: v[:2] for k, v in c["tensors"].items()})),
        "labels-00000001.pt",
        r"with shape \(2,.*records 3 rows",
    ),
    (
        "a segment's steps changed",
        lambda p: _rewrite_data(
            p, lambda c: c["tensors"].update({k: v[:, :5] for k, v in c["tensors"].items() if v.ndim > 1})
        ),
        "labels-00000001.pt",
        r"do not match the buffer's schema.*'segment_length': \(6, 5\)",
    ),
    (
        "an entry missing",
        lambda p: _rewrite_data(p, lambda c: c["tensors"].pop("annotated")),
        "labels-00000001.pt",
        r"holds the entries \[.*\], expected \[.*'annotated'",
    ),
    (
        "a query id twice",
        lambda p: _rewrite_data(p, lambda c: c.__setitem__("query_ids", ["a", "a", None])),
        "labels-00000001.pt",
        "holds a query id twice",
    ),
    (
        "query ids not strings",
        lambda p: _rewrite_data(p, lambda c: c.__setitem__("query_ids", [1, 2, 3])),
        "labels-00000001.pt",
        "holds query ids that are not 3 strings or None",
    ),
    (
        "store is a file",
        lambda p: (shutil.rmtree(p), p.write_bytes(b"labels")),
        "b",
        "is a file, not a PreferenceBuffer folder",
    ),
]


@pytest.mark.parametrize("damage, file, message", [c[1:] for c in DAMAGED], ids=[c[0] for c in DAMAGED])
def test_a_damaged_store_is_a_clear_error_and_is_left_as_it_is(tmp_path, damage, file, message):
    from torchrl_annopref.data import PreferenceStoreError

    path = tmp_path / "b"
    PreferenceBuffer(10, path=path).extend(make_queries(3), query_ids=["a", "b", "c"])
    damage(path)
    before = snapshot(path)
    for opening in (lambda: PreferenceBuffer(10, path=path), lambda: PreferenceBuffer.load(path)):
        with pytest.raises(PreferenceStoreError, match=message) as raised:
            opening()
        assert str(raised.value).startswith(str(path / file if file != "b" else path))
        assert str(raised.value).endswith(
            "nothing was changed: restore the file, or move the folder away to start a new store."
        )
    assert snapshot(path) == before


DAMAGED_FORMAT_1 = [
    (
        "preferences truncated to 0 bytes",
        lambda p: (p / "replay_buffer/storage/preference.memmap").write_bytes(b""),
        "replay_buffer/storage/preference.memmap",
        r"is 0 bytes, expected 40 \(torch.float32 \[10\]\): truncated",
    ),
    (
        "observations missing",
        lambda p: (p / "replay_buffer/storage/segment_1/observation.memmap").unlink(),
        "replay_buffer/storage/segment_1/observation.memmap",
        r"observation\.memmap is missing\. The PreferenceBuffer",
    ),
    (
        "preferences random bytes",
        lambda p: (p / "replay_buffer/storage/preference.memmap").write_bytes(
            torch.tensor([0.5, 1e25, 3.0] + [0.0] * 7).numpy().tobytes()
        ),
        "replay_buffer/storage",
        r"'preference' must be 0, 0.5 or 1.*e\+24",
    ),
    (
        "observations NaN",
        lambda p: (p / "replay_buffer/storage/segment_0/observation.memmap").write_bytes(
            torch.full((10 * 6 * 4,), float("nan")).numpy().tobytes()
        ),
        "replay_buffer/storage",
        r"'segment_0', 'observation'.*NaN or inf",
    ),
    (
        "index not JSON",
        lambda p: (p / "preference_buffer.json").write_text('{"format": 1,'),
        "preference_buffer.json",
        "is not valid JSON",
    ),
    (
        "index missing",
        lambda p: (p / "preference_buffer.json").unlink(),
        "preference_buffer.json",
        r"is missing, but .* holds \['replay_buffer'\]",
    ),
    (
        "storage index not JSON",
        lambda p: (p / "replay_buffer/storage/meta.json").write_text("{"),
        "replay_buffer/storage/meta.json",
        "is not valid JSON",
    ),
]


@pytest.mark.parametrize(
    "damage, file, message", [c[1:] for c in DAMAGED_FORMAT_1], ids=[c[0] for c in DAMAGED_FORMAT_1]
)
def test_a_damaged_format_1_store_is_a_clear_error_and_is_left_as_it_is(tmp_path, damage, file, message):
    from torchrl_annopref.data import PreferenceStoreError

    path = tmp_path / "b"
    write_format_1(path, make_queries(3), 10)
    damage(path)
    before = snapshot(path)
    with pytest.raises(PreferenceStoreError, match=message) as raised:
        PreferenceBuffer(10, path=path)
    assert str(raised.value).startswith(str(path / file))
    assert snapshot(path) == before


# -- properties: whatever the damage or the input, refused by name or harmless ----------------------
@functools.lru_cache(maxsize=1)
def _stored_files() -> tuple[dict, dict]:
    """The files of a small stored buffer, and its rows and ids: each example writes them afresh."""
    with tempfile.TemporaryDirectory() as folder:
        buf = PreferenceBuffer(10, path=Path(folder) / "b")
        buf.extend(make_queries(3, env_reward=True), query_ids=["a", "b", "c"])
        return {p.name: p.read_bytes() for p in (Path(folder) / "b").iterdir()}, {"rows": buf[:], "ids": buf.query_ids}


corruption = st.tuples(
    st.sampled_from(["preference_buffer.json", "labels-00000001.pt"]),
    st.one_of(
        st.tuples(st.just("truncate"), st.floats(0, 1, exclude_max=True)),
        st.tuples(st.just("flip"), st.floats(0, 1, exclude_max=True), st.integers(1, 255)),
        st.tuples(st.just("append"), st.binary(min_size=1, max_size=8)),
    ),
)


@settings(max_examples=60, deadline=None)
@given(corruption)
def test_any_corruption_of_a_stored_file_is_refused_by_name_or_changes_nothing(damage):
    from torchrl_annopref.data import PreferenceStoreError

    files, original = _stored_files()
    name, (kind, *how) = damage
    data = files[name]
    if kind == "truncate":
        damaged = data[: int(how[0] * len(data))]
    elif kind == "flip":
        at = int(how[0] * len(data))
        damaged = data[:at] + bytes([data[at] ^ how[1]]) + data[at + 1 :]
    else:
        damaged = data + how[0]
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "b"
        path.mkdir()
        for file, content in {**files, name: damaged}.items():
            (path / file).write_bytes(content)
        before = snapshot(path)
        try:
            buf = PreferenceBuffer(10, path=path)
        except PreferenceStoreError as e:
            assert str(e).startswith(str(path / name))
        else:  # only a change JSON does not see (whitespace, say) may load, and then exactly as stored
            assert name == "preference_buffer.json" and json.loads(damaged) == json.loads(data)
            assert _equal(buf[:], original["rows"]) and buf.query_ids == original["ids"]
        assert snapshot(path) == before


@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(st.sampled_from([0.0, 0.5, 1.0]), st.floats(width=32)), min_size=3, max_size=3))
def test_extend_stores_exactly_the_preferences_0_half_and_1(preferences):
    buf = PreferenceBuffer(10)
    q = make_queries(3)
    q["preference"] = torch.tensor(preferences, dtype=torch.float32)
    if all(p in (0.0, 0.5, 1.0) for p in preferences):
        buf.extend(q)
        assert buf[:]["preference"].tolist() == preferences
    else:
        with pytest.raises(ValueError, match="'preference'"):
            buf.extend(q)
        assert len(buf) == 0


FLOAT_ENTRIES = [
    ("segment_0", "observation"),
    ("segment_1", "observation"),
    ("segment_0", "action"),
    ("segment_1", "action"),
    ("segment_0", "env_reward"),
    ("segment_1", "env_reward"),
]


@settings(max_examples=40, deadline=None)
@given(
    st.sampled_from(FLOAT_ENTRIES), st.integers(0, 10_000), st.sampled_from([float("nan"), float("inf"), -float("inf")])
)
def test_extend_refuses_any_non_finite_value_by_name(key, position, value):
    q = make_queries(2, env_reward=True)
    flat = q[key].view(-1)
    flat[position % flat.numel()] = value
    buf = PreferenceBuffer(10)
    with pytest.raises(ValueError, match=re.escape(repr(key)) + ".*NaN or inf"):
        buf.extend(q)
    assert len(buf) == 0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(st.text(max_size=3), st.integers(), st.none()), min_size=2, max_size=2))
def test_query_ids_are_stored_only_when_distinct_new_strings(ids):
    buf = PreferenceBuffer(10)
    buf.extend(make_queries(1), query_ids=["a"])
    valid = all(isinstance(i, str) and i for i in ids) and len(set(ids)) == 2 and "a" not in ids
    if valid:
        buf.extend(make_queries(2, seed=1), query_ids=ids)
        assert buf.query_ids == ["a", *ids]
    else:
        with pytest.raises((TypeError, ValueError), match="query_ids|already stored"):
            buf.extend(make_queries(2, seed=1), query_ids=ids)
        assert buf.query_ids == ["a"]


# -- the index's values, the data file's layout and the boundaries, with their exact messages -------------
def _problem(path: Path, file: str, problem: str) -> str:
    """The whole message a damaged store raises: the file, the problem, what was (not) done."""
    return (
        f"{path / file} {problem}. The PreferenceBuffer was not loaded and nothing was changed: "
        "restore the file, or move the folder away to start a new store."
    )


SCHEMA = {"segment_length": 6, "observation_dim": 4, "action_dim": 2, "env_reward": False}
BAD_INDEX = [  # (what the index records, the exact problem)
    ({"length": True}, "has length=True, expected int"),
    ({"capacity": 2.5}, "has capacity=2.5, expected int"),
    ({"data_sha256": 7}, "has data_sha256=7, expected str or NoneType"),
    (
        {"format": True},
        "has format True; this version of torchrl-annopref reads formats 1 and 2 (was it written by a newer one?)",
    ),
    ({"length": -1}, "records length -1 and capacity 10"),
    ({"capacity": 0, "length": 0, "schema": None, "data": None}, "records length 0 and capacity 0"),
    ({"schema": None}, "records 3 rows but no schema"),
    ({"length": 0, "data": None}, "records 0 rows but a schema"),
    (
        {"schema": {**SCHEMA, "segment_length": 0}},
        "has the schema {'segment_length': 0, 'observation_dim': 4, 'action_dim': 2, "
        "'env_reward': False}, expected positive ints",
    ),
    (
        {"schema": {**SCHEMA, "env_reward": 0}},
        "has the schema {'segment_length': 6, 'observation_dim': 4, 'action_dim': 2, "
        "'env_reward': 0}, expected positive ints",
    ),
    ({"data": None}, "names the data file None for 3 rows"),
]


@pytest.mark.parametrize("change, problem", BAD_INDEX, ids=[str(c[0]) for c in BAD_INDEX])
def test_an_index_with_a_wrong_value_is_refused_with_the_whole_message(tmp_path, change, problem):
    from torchrl_annopref.data import PreferenceStoreError

    path = tmp_path / "b"
    PreferenceBuffer(10, path=path).extend(make_queries(3), query_ids=["a", "b", "c"])
    _rewrite_index(path, {**_index(path), **change})
    before = snapshot(path)
    with pytest.raises(PreferenceStoreError) as raised:
        PreferenceBuffer.load(path)
    message = str(raised.value)
    if problem.endswith("expected positive ints"):  # the message goes on to name the int keys and the bool one
        problem += " ['action_dim', 'observation_dim', 'segment_length'] and a bool env_reward"
    assert message == _problem(path, "preference_buffer.json", problem)
    assert snapshot(path) == before


class _NotATensor:  # anything torch.load(weights_only=True) must refuse to unpickle
    pass


BAD_DATA = [  # (how the data file's content is changed, checksums made to match; the exact problem)
    (
        lambda c: c.__setitem__("extra", 1),
        "is not a PreferenceBuffer data file (expected a dict of 'tensors' and 'query_ids')",
    ),
    (
        lambda c: c.__setitem__("tensors", [1]),
        "is not a PreferenceBuffer data file (expected a dict of 'tensors' and 'query_ids')",
    ),
    (lambda c: c.__setitem__("query_ids", ("a", "b", "c")), "holds query ids that are not 3 strings or None"),
    (lambda c: c.__setitem__("query_ids", ["a", "", None]), "holds query ids that are not 3 strings or None"),
    (lambda c: c.__setitem__("query_ids", ["a", "b", "a"]), "holds a query id twice"),
    (
        lambda c: c.__setitem__("query_ids", ["a", _NotATensor(), None]),
        "cannot be read by torch.load (UnpicklingError)",
    ),
    (_set_tensor("preference", [0.0, 1.0, 1.0]), "holds 'preference' as list, expected torch.float32"),
    (
        _set_tensor("annotated", torch.tensor(True)),
        "holds 'annotated' with shape (), but preference_buffer.json records 3 rows",
    ),
    (
        _set_tensor("preference", torch.tensor([0.0, 0.7, 1.0])),
        "holds values a PreferenceBuffer refuses: 'preference' must be 0, 0.5 or 1 (P(segment_1 ≻ segment_0)), got [0.699999988079071]",
    ),
]


@pytest.mark.parametrize("mutate, problem", BAD_DATA, ids=[c[1][:40] + str(i) for i, c in enumerate(BAD_DATA)])
def test_a_data_file_with_a_wrong_layout_is_refused_with_the_whole_message(tmp_path, mutate, problem):
    from torchrl_annopref.data import PreferenceStoreError

    path = tmp_path / "b"
    PreferenceBuffer(10, path=path).extend(make_queries(3), query_ids=["a", "b", "c"])
    meta = _index(path)  # _rewrite_data, but with torch.save's pickler for the object that is no tensor
    content = torch.load(path / meta["data"], weights_only=True)
    mutate(content)
    data = io.BytesIO()
    torch.save(content, data)
    (path / meta["data"]).write_bytes(data.getvalue())
    _rewrite_index(
        path, {**meta, "data_bytes": len(data.getvalue()), "data_sha256": hashlib.sha256(data.getvalue()).hexdigest()}
    )
    before = snapshot(path)
    with pytest.raises(PreferenceStoreError) as raised:
        PreferenceBuffer(10, path=path)
    assert str(raised.value) == _problem(path, "labels-00000001.pt", problem)
    assert snapshot(path) == before


def test_the_smallest_and_fullest_stores_load_exactly(tmp_path):
    empty = PreferenceBuffer(3)
    empty.save(tmp_path / "empty")  # an empty store: no data file, length 0, no schema
    assert sorted(p.name for p in (tmp_path / "empty").iterdir()) == ["preference_buffer.json"]
    assert {k: v for k, v in _index(tmp_path / "empty").items() if k != "meta_sha256"} == {
        "format": 2,
        "capacity": 3,
        "length": 0,
        "schema": None,
        "data": None,
        "data_bytes": 0,
        "data_sha256": None,
    }
    loaded = PreferenceBuffer.load(tmp_path / "empty")
    assert len(loaded) == 0 and loaded.segment_length is None and loaded.num_annotated == 0 and loaded.query_ids == []
    one = PreferenceBuffer(1, path=tmp_path / "one")  # capacity 1, filled, one step per segment
    q = make_queries(1, T=1)
    one.extend(q, query_ids=["only"])
    again = PreferenceBuffer(1, path=tmp_path / "one")
    assert _equal(again[:], q) and again.query_ids == ["only"] and again.segment_length == 1
    with pytest.raises(
        ValueError,
        match=r"^PreferenceBuffer is full: 1 of 1 queries stored, cannot add 1 more\. Create a larger buffer\.$",
    ):
        again.extend(make_queries(1, T=1, seed=1))
    full = PreferenceBuffer(4, path=tmp_path / "full")
    full.extend(make_queries(4))  # exactly to capacity: allowed
    assert len(PreferenceBuffer(4, path=tmp_path / "full")) == 4
    old = make_queries(1)
    write_format_1(tmp_path / "v1", old, 5)  # a format-1 store of one row
    assert _equal(PreferenceBuffer.load(tmp_path / "v1")[:], old)


def test_each_save_writes_the_next_data_file_its_checksums_and_removes_the_previous_one(tmp_path):
    path = tmp_path / "b"
    buf = PreferenceBuffer(10, path=path)
    for i in range(3):
        buf.extend(make_queries(1, seed=i), query_ids=[f"q{i}"])
    assert sorted(p.name for p in path.iterdir()) == ["labels-00000003.pt", "preference_buffer.json"]
    meta, blob = _index(path), (path / "labels-00000003.pt").read_bytes()
    content = {k: v for k, v in meta.items() if k != "meta_sha256"}
    assert content == {
        "format": 2,
        "capacity": 10,
        "length": 3,
        "schema": SCHEMA,
        "data": "labels-00000003.pt",
        "data_bytes": len(blob),
        "data_sha256": hashlib.sha256(blob).hexdigest(),
    }
    assert (
        meta["meta_sha256"]
        == hashlib.sha256(json.dumps(content, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    )
    stored = torch.load(io.BytesIO(blob), weights_only=True)
    assert stored["query_ids"] == ["q0", "q1", "q2"]
    assert torch.equal(stored["tensors"]["segment_1/action"], buf[:]["segment_1", "action"])


def test_the_stored_files_get_the_users_umask(tmp_path):
    import os

    umask = os.umask(0o022)
    try:
        buf = PreferenceBuffer(10, path=tmp_path / "b")
        buf.extend(make_queries(1))
        buf.extend(make_queries(1, seed=1))  # the in-place path too
        modes = {p.name: p.stat().st_mode & 0o777 for p in (tmp_path / "b").iterdir()}
    finally:
        os.umask(umask)
    assert modes == {"labels-00000002.pt": 0o644, "preference_buffer.json": 0o644}


def test_sample_and_iterate_follow_the_generator_and_the_order(tmp_path):
    buf = PreferenceBuffer(10)
    q = make_queries(7)
    buf.extend(q)
    expected = torch.randint(7, (5,), generator=torch.Generator().manual_seed(3))
    assert _equal(buf.sample(5, generator=torch.Generator().manual_seed(3)), q[expected])
    order = torch.randperm(7, generator=torch.Generator().manual_seed(4))
    assert _equal(torch.cat(list(buf.iterate(3, generator=torch.Generator().manual_seed(4)))), q[order])
    assert _equal(torch.cat(list(buf.iterate(3, shuffle=False))), q)
    with pytest.raises(RuntimeError, match=r"^cannot sample from an empty PreferenceBuffer\.$"):
        PreferenceBuffer(3).sample(2)


def test_fsync_tree_fsyncs_every_file_then_its_folder(tmp_path, monkeypatch):
    import os

    from torchrl_annopref.data.durable import fsync_tree

    (tmp_path / "tree" / "inner").mkdir(parents=True)
    for name in ("a.bin", "inner/b.bin", "inner/c.bin"):
        (tmp_path / "tree" / name).write_bytes(b"x")
    synced, real_fsync = [], os.fsync

    def recording_fsync(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", recording_fsync)
    fsync_tree(tmp_path / "tree")
    tree = tmp_path / "tree"
    assert sorted(synced) == sorted(
        str(p) for p in [tree, tree / "a.bin", tree / "inner", tree / "inner/b.bin", tree / "inner/c.bin"]
    )
    assert synced.index(str(tree / "inner")) > max(synced.index(str(tree / "inner" / n)) for n in ("b.bin", "c.bin"))
    assert synced[-1] == str(tree)  # the top folder last, once everything in it is durable


def test_write_file_writes_every_byte_when_the_kernel_takes_a_few_at_a_time(tmp_path, monkeypatch):
    import os

    from torchrl_annopref.data.durable import write_file

    calls, real_write = [], os.write

    def short_write(fd, data):  # a pipe, a signal or a full disk may write fewer bytes than asked
        calls.append(len(data))
        assert len(calls) < 100, "write_file keeps rewriting the same bytes"
        return real_write(fd, bytes(data[:7]))

    monkeypatch.setattr(os, "write", short_write)
    write_file(tmp_path / "f", bytes(range(50)))
    monkeypatch.undo()
    assert (tmp_path / "f").read_bytes() == bytes(range(50)) and calls == [50, 43, 36, 29, 22, 15, 8, 1]


def test_repr_names_the_size_capacity_and_schema():
    buf = PreferenceBuffer(5)
    assert repr(buf) == "PreferenceBuffer(len=0, capacity=5, schema=None)"
    buf.extend(make_queries(2, T=3))
    assert repr(buf) == (
        "PreferenceBuffer(len=2, capacity=5, schema={'segment_length': 3, 'observation_dim': 4, "
        "'action_dim': 2, 'env_reward': False})"
    )


def test_format_1_rows_and_dtypes_are_checked_against_the_index(tmp_path):
    from torchrl_annopref.data import PreferenceStoreError

    full = make_queries(4)
    write_format_1(tmp_path / "full", full, 4)  # every row of the storage in use
    assert _equal(PreferenceBuffer(4, path=tmp_path / "full")[:], full)
    write_format_1(tmp_path / "short", make_queries(3), 3)  # the index records more rows than the storage holds
    meta = json.loads((tmp_path / "short" / "preference_buffer.json").read_text())
    (tmp_path / "short" / "preference_buffer.json").write_text(json.dumps({**meta, "capacity": 10, "length": 5}))
    with pytest.raises(PreferenceStoreError) as raised:
        PreferenceBuffer(10, path=tmp_path / "short")
    assert str(raised.value) == _problem(
        tmp_path / "short", "replay_buffer/storage", "holds (3,) rows, preference_buffer.json records 5"
    )
    storage_meta = tmp_path / "full" / "replay_buffer" / "storage" / "meta.json"
    entries = json.loads(storage_meta.read_text())
    storage_meta.write_text(json.dumps({**entries, "preference": {**entries["preference"], "dtype": "torch.float99"}}))
    with pytest.raises(PreferenceStoreError) as raised:
        PreferenceBuffer(4, path=tmp_path / "full")
    assert str(raised.value) == _problem(
        tmp_path / "full", "replay_buffer/storage/meta.json", "gives 'preference' the dtype 'torch.float99'"
    )


def test_a_first_save_into_new_folders_and_after_a_failed_one(tmp_path, monkeypatch):
    import os

    nested = tmp_path / "runs" / "seed-0" / "labels"  # folders that do not exist yet are made
    PreferenceBuffer(5, path=nested).extend(make_queries(1))
    assert len(PreferenceBuffer(5, path=nested)) == 1
    real_replace = os.replace

    def killed(source, destination):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(os, "replace", killed)
    buf = PreferenceBuffer(5, path=tmp_path / "b")
    with pytest.raises(OSError, match="Input/output"):
        buf.extend(make_queries(1))
    left = [p.name for p in tmp_path.iterdir() if p.name.startswith(".b.tmp-")]
    assert len(left) == 1 and re.fullmatch(r"\.b\.tmp-[0-9a-f]{12}", left[0]) and not (tmp_path / "b").exists()
    monkeypatch.setattr(os, "replace", real_replace)
    buf.extend(make_queries(1))  # the next save commits and removes what the failed one left
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b", "runs"]


def test_refused_input_gets_its_whole_message_and_the_buffer_keeps_float32():
    buf = PreferenceBuffer(20)
    buf.extend(make_queries(4), query_ids=["a", "b", "c", "d"])
    cases = [  # (queries, ids, error, the whole message)
        ({"preference": torch.zeros(2)}, None, TypeError, "queries must be a TensorDict, got dict."),
        (make_queries(0), None, ValueError, "queries is empty."),
        (make_queries(2), "cd", TypeError, "query_ids must be a sequence of strings, got one string."),
        (
            make_queries(9),
            ["a0", "c0", "c0", "d0", "d0", "e0", "e0", "f0", "f0"],
            ValueError,
            "query_ids repeat ['c0', 'd0', 'e0'].",
        ),
        (
            make_queries(4),
            ["d", "c", "b", "a"],
            ValueError,
            "queries ['a', 'b', 'c'] are already stored: a label is stored once.",
        ),
        (
            _bad(lambda q: q.set(("segment_0", "observation"), torch.zeros(3, 6, 4, dtype=torch.int64))),
            None,
            TypeError,
            "('segment_0', 'observation') must be a floating-point tensor, got dtype torch.int64.",
        ),
        (
            _bad(lambda q: q.set(("segment_1", "explanation"), torch.zeros(3, 6))),
            None,
            TypeError,
            "('segment_1', 'explanation') must be a bool mask, got dtype torch.float32.",
        ),
        (
            _bad(lambda q: q.set(("segment_0", "explanation"), torch.zeros(3, 5, dtype=torch.bool))),
            None,
            ValueError,
            "('segment_0', 'explanation') must be [N, T] = [3, 6] (one mark per segment step), got shape (3, 5).",
        ),
    ]
    for queries, ids, error, message in cases:
        with pytest.raises(error) as raised:
            buf.extend(queries, query_ids=ids)
        assert str(raised.value) == message
    assert len(buf) == 4
    q = make_queries(1, seed=1)
    q["segment_0", "observation"] = q["segment_0", "observation"].double() / 3  # stored as float32, rounded once
    buf.extend(q)
    stored = buf[4:]["segment_0", "observation"]
    assert stored.dtype == torch.float32 and torch.equal(stored, q["segment_0", "observation"].float())


# -- TorchRL's conventions: storage, batch_size, iteration, state_dict, dumps/loads -----------------
def test_state_dict_round_trip_is_exact_and_loads_only_into_an_empty_buffer(tmp_path):
    buf = PreferenceBuffer(10)
    buf.extend(make_queries(3, env_reward=True), query_ids=["a", "b", "c"])
    buf.extend(make_queries(2, seed=1, env_reward=True))  # rows without ids
    file = tmp_path / "state.pt"
    torch.save(buf.state_dict(), file)
    state = torch.load(file, weights_only=True)  # plain types only
    assert state["capacity"] == 10 and state["query_ids"] == ["a", "b", "c", None, None]
    again = PreferenceBuffer(10)
    again.load_state_dict(state)
    assert _equal(again[:], buf[:]) and again.query_ids == buf.query_ids and repr(again) == repr(buf)
    with pytest.raises(ValueError, match="schema"):  # the schema came back with the rows
        again.extend(make_queries(1, T=5, env_reward=True))
    with pytest.raises(ValueError, match=r"\['a'\] are already stored"):  # and the ids
        again.extend(make_queries(1, seed=2, env_reward=True), query_ids=["a"])
    durable = PreferenceBuffer(10, path=tmp_path / "b")  # stored at path before it is in memory
    durable.load_state_dict(state)
    reopened = PreferenceBuffer(10, path=tmp_path / "b")
    assert _equal(reopened[:], buf[:]) and reopened.query_ids == buf.query_ids
    empty = PreferenceBuffer(10)
    empty.load_state_dict(PreferenceBuffer(10).state_dict())
    assert len(empty) == 0 and empty.segment_length is None

    before = snapshot(tmp_path / "b")
    with pytest.raises(RuntimeError) as raised:
        reopened.load_state_dict(state)
    assert str(raised.value) == (
        "load_state_dict would replace the 5 labels this PreferenceBuffer holds, and labels "
        "are never overwritten: load_state_dict into an empty buffer."
    )
    assert snapshot(tmp_path / "b") == before and len(reopened) == 5
    labels = state["labels"]
    for bad, error, message in [
        ({**state, "capacity": 20}, ValueError, r"^the state_dict is of a PreferenceBuffer of capacity 20, not 10; "),
        (
            {**state, "extra": 1},
            ValueError,
            "^"
            + re.escape(
                "state_dict must be a PreferenceBuffer.state_dict(): a dict of 'capacity', 'labels' and "
                "'query_ids', got ['capacity', 'extra', 'labels', 'query_ids']."
            )
            + "$",
        ),
        (
            "state.pt",  # the file, not what torch.load read from it: shown as it is
            ValueError,
            "^"
            + re.escape(
                "state_dict must be a PreferenceBuffer.state_dict(): a dict of 'capacity', 'labels' and "
                "'query_ids', got 'state.pt'."
            )
            + "$",
        ),
        ({**state, "query_ids": ["a", "a", None, None, None]}, ValueError, r"query_ids repeat \['a'\]"),
        ({**state, "query_ids": ["a", 3, None, None, None]}, TypeError, "non-empty strings, got 3"),
        (
            {**state, "query_ids": []},
            ValueError,
            r"^the state_dict's query_ids must be a list of one id \(a string or None\) per row of its labels\.$",
        ),
        (
            {**state, "labels": {**labels, "preference": torch.tensor([0.0, 0.3, 1.0, 1.0, 1.0])}},
            ValueError,
            r"'preference' must be 0, 0.5 or 1",
        ),
    ]:
        target = PreferenceBuffer(10, path=tmp_path / "refused")
        with pytest.raises(error, match=message):
            target.load_state_dict(bad)
        assert len(target) == 0 and not (tmp_path / "refused").exists()


def test_dumps_and_loads_round_trip_through_the_store_format(tmp_path):
    buf = PreferenceBuffer(10)
    buf.extend(make_queries(4, env_reward=True), query_ids=["a", "b", "c", "d"])
    buf.dumps(tmp_path / "dumped")
    buf.save(tmp_path / "saved")  # the alias writes the same bytes
    files = {name: {p.name: p.read_bytes() for p in (tmp_path / name).iterdir()} for name in ("dumped", "saved")}
    assert files["dumped"] == files["saved"] and sorted(files["dumped"]) == [
        "labels-00000001.pt",
        "preference_buffer.json",
    ]
    again = PreferenceBuffer(10)
    again.loads(tmp_path / "dumped")
    assert _equal(again[:], buf[:]) and again.query_ids == buf.query_ids and repr(again) == repr(buf)
    durable = PreferenceBuffer(10, path=tmp_path / "durable")
    durable.loads(tmp_path / "dumped")  # stored at its own path too
    assert _equal(PreferenceBuffer(10, path=tmp_path / "durable")[:], buf[:])
    with pytest.raises(RuntimeError, match=r"^loads would replace the 4 labels this PreferenceBuffer holds"):
        again.loads(tmp_path / "saved")
    with pytest.raises(ValueError, match=r"^the PreferenceBuffer at .*dumped has capacity 10, not 20; "):
        PreferenceBuffer(20).loads(tmp_path / "dumped")
    with pytest.raises(FileNotFoundError, match="no PreferenceBuffer at"):
        PreferenceBuffer(10).loads(tmp_path / "nothing")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="refusing to write over it"):  # dumps refuses what save refuses
        buf.dumps(tmp_path / "mine")
    assert [p.name for p in (tmp_path / "mine").iterdir()] == ["notes.txt"]


@pytest.mark.parametrize("damage, file, message", [c[1:] for c in DAMAGED], ids=[c[0] for c in DAMAGED])
def test_loads_refuses_a_damaged_store_as_opening_it_does(tmp_path, damage, file, message):
    from torchrl_annopref.data import PreferenceStoreError

    path = tmp_path / "b"
    buf = PreferenceBuffer(10)
    buf.extend(make_queries(3), query_ids=["a", "b", "c"])
    buf.dumps(path)
    damage(path)
    before = snapshot(path)
    target = PreferenceBuffer(10, path=tmp_path / "target")
    with pytest.raises(PreferenceStoreError, match=message) as raised:
        target.loads(path)
    assert str(raised.value).startswith(str(path / file if file != "b" else path))
    assert len(target) == 0 and snapshot(path) == before and not (tmp_path / "target").exists()


def test_a_default_batch_size_serves_sample_iterate_and_iteration():
    buf = PreferenceBuffer(10, batch_size=4)
    buf.extend(make_queries(7))
    assert buf.batch_size == 4 and buf.sample().batch_size == (4,) and buf.sample(2).batch_size == (2,)
    expected = torch.randint(7, (4,), generator=torch.Generator().manual_seed(3))
    assert _equal(buf.sample(generator=torch.Generator().manual_seed(3)), buf[expected])
    assert [len(b) for b in buf.iterate()] == [4, 3] and [len(b) for b in buf.iterate(5)] == [5, 2]
    assert [len(b) for b in buf] == [4, 3]
    none = PreferenceBuffer(10)
    none.extend(make_queries(2))
    message = (
        "this PreferenceBuffer has no batch_size: pass one to sample() or iterate(), or build "
        "it with PreferenceBuffer(..., batch_size=...) (which iterating the buffer needs)."
    )
    for read in (none.sample, none.iterate, lambda: iter(none), lambda: list(none)):
        with pytest.raises(RuntimeError) as raised:
            read()
        assert str(raised.value) == message
    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match=rf"^batch_size must be a positive int, got {bad!r}\.$"):
            PreferenceBuffer(10, batch_size=bad)
        with pytest.raises(ValueError, match=r"^batch_size must be a positive int"):
            buf.sample(bad)
        with pytest.raises(ValueError, match=r"^batch_size must be a positive int"):
            buf.iterate(bad)
    with pytest.raises(RuntimeError, match=r"^cannot sample from an empty PreferenceBuffer\.$"):
        PreferenceBuffer(3, batch_size=2).sample()
    assert list(PreferenceBuffer(3, batch_size=2)) == []  # an empty epoch


def _first_values(batches) -> list[float]:
    """Rows told apart by their first observation value (random normals: distinct)."""
    return [float(v) for b in batches for v in b["segment_0", "observation"][:, 0, 0]]


def test_iterating_the_buffer_gives_every_label_once_per_pass_in_a_new_order():
    buf = PreferenceBuffer(20, batch_size=3)
    buf.extend(make_queries(10))
    stored = sorted(_first_values([buf[:]]))
    orders = []
    for _ in range(3):
        batches = list(buf)
        assert [len(b) for b in batches] == [3, 3, 3, 1]
        assert sorted(_first_values(batches)) == stored  # each label exactly once
        orders.append(_first_values(batches))
    assert len({tuple(o) for o in orders}) == 3  # shuffled anew each pass
    torch.manual_seed(5)
    by_iter = _first_values(buf)
    torch.manual_seed(5)
    assert by_iter == _first_values(buf.iterate())  # iter(buffer) is iterate() with the default batch size


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 12), st.integers(1, 15), st.booleans())
def test_every_epoch_covers_every_label_exactly_once(n, batch_size, shuffle):
    buf = PreferenceBuffer(12, batch_size=batch_size)
    buf.extend(make_queries(n, seed=n))
    batches = list(buf.iterate(shuffle=shuffle))
    assert [len(b) for b in batches] == [batch_size] * (n // batch_size) + ([n % batch_size] if n % batch_size else [])
    assert sorted(_first_values(batches)) == sorted(_first_values([buf[:]]))


def test_another_torchrl_storage_holds_the_labels(tmp_path):
    from torchrl.data import LazyMemmapStorage, LazyTensorStorage

    q = make_queries(6, env_reward=True)
    plain = PreferenceBuffer(10)
    plain.extend(q)
    memmap = PreferenceBuffer(
        storage=LazyMemmapStorage(10, scratch_dir=tmp_path / "scratch")
    )  # capacity from the storage
    assert memmap.capacity == 10 and isinstance(memmap.storage, LazyMemmapStorage)
    memmap.extend(q, query_ids=[f"q{i}" for i in range(6)])
    assert _equal(memmap[:], plain[:]) and memmap.num_annotated == plain.num_annotated
    assert _equal(
        memmap.sample(5, generator=torch.Generator().manual_seed(1)),
        plain.sample(5, generator=torch.Generator().manual_seed(1)),
    )
    assert any((tmp_path / "scratch").rglob("*.memmap"))  # the rows are in its files
    durable = PreferenceBuffer(10, storage=LazyMemmapStorage(10), path=tmp_path / "b")  # memmap rows, durable store
    durable.extend(q)
    assert _equal(PreferenceBuffer(10, path=tmp_path / "b")[:], q)
    reopened = PreferenceBuffer(storage=LazyTensorStorage(10, device="auto"), path=tmp_path / "b")
    assert _equal(reopened[:], q)
    loaded = PreferenceBuffer.load(tmp_path / "b", storage=LazyMemmapStorage(10), batch_size=2)
    assert _equal(loaded[:], q) and isinstance(loaded.storage, LazyMemmapStorage) and loaded.batch_size == 2
    with pytest.raises(ValueError, match=r"^the PreferenceBuffer at .*b has capacity 10, not 12; "):
        PreferenceBuffer.load(tmp_path / "b", storage=LazyMemmapStorage(12))
    with pytest.raises(ValueError, match=r"^the PreferenceBuffer at .*b has capacity 10, not 12; "):
        PreferenceBuffer(storage=LazyTensorStorage(12), path=tmp_path / "b")


def test_a_storage_a_preference_buffer_cannot_use_is_refused_by_name(tmp_path):
    from tensordict import TensorDict
    from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ListStorage, TensorStorage

    used = LazyTensorStorage(10)
    ReplayBuffer(storage=used).extend(make_queries(2))
    emptied = LazyTensorStorage(10)  # its rows are gone, but their shapes are fixed
    used_once = ReplayBuffer(storage=emptied)
    used_once.extend(make_queries(2, T=3))
    used_once.empty()
    cases = [  # (capacity, storage, path, error, the whole message)
        (None, None, None, TypeError, "PreferenceBuffer needs a capacity or a storage."),
        (
            10,
            ListStorage(10),
            None,
            TypeError,
            "storage must be a TorchRL TensorStorage (such as LazyTensorStorage or "
            "LazyMemmapStorage), got ListStorage: the labels are stored as one TensorDict of fixed shapes.",
        ),
        (
            None,
            used,
            None,
            ValueError,
            "storage must be empty and not initialised (a lazy storage), got a LazyTensorStorage "
            "holding 2 rows: a PreferenceBuffer holds only the labels it checked.",
        ),
        (
            None,
            TensorStorage(TensorDict({"x": torch.zeros(10)}, [10])),
            None,
            ValueError,
            "storage must be empty and not initialised (a lazy storage), got a TensorStorage holding 10 rows: "
            "a PreferenceBuffer holds only the labels it checked.",
        ),
        (
            None,
            emptied,
            None,
            ValueError,
            "storage must be empty and not initialised (a lazy storage), got a LazyTensorStorage "
            "holding 0 rows: a PreferenceBuffer holds only the labels it checked.",
        ),
        (None, LazyTensorStorage(0), None, ValueError, "the storage's max_size must be a positive int, got 0."),
        (
            None,
            LazyTensorStorage(10, ndim=2),
            None,
            ValueError,
            "storage must have ndim=1 (queries are [N]), got a LazyTensorStorage with ndim=2.",
        ),
        (
            None,
            LazyTensorStorage(10, device="meta"),
            None,
            ValueError,
            "storage must keep its rows on the CPU, got a LazyTensorStorage on meta: labels are stored on the CPU; "
            "device= puts the batches of sample() and iterate() on another device.",
        ),
        (
            12,
            LazyTensorStorage(10),
            None,
            ValueError,
            "capacity 12 and the LazyTensorStorage's max_size 10 differ: give one of them.",
        ),
        (0, LazyTensorStorage(10), None, ValueError, "capacity must be a positive int, got 0."),
        (
            None,
            LazyMemmapStorage(10, scratch_dir=tmp_path / "b" / "rows"),
            tmp_path / "b",
            ValueError,
            f"the LazyMemmapStorage's scratch_dir {tmp_path / 'b' / 'rows'} is inside path {tmp_path / 'b'}: its files, "
            "written in place, are not part of the store's commit; give a scratch_dir outside path.",
        ),
    ]
    for capacity, storage, path, error, message in cases:
        with pytest.raises(error) as raised:
            PreferenceBuffer(capacity, storage=storage, path=path)
        assert str(raised.value) == message
    assert not (tmp_path / "b").exists()
    assert PreferenceBuffer(10, storage=LazyTensorStorage(10)).capacity == 10  # agreeing is fine
    beside = PreferenceBuffer(storage=LazyMemmapStorage(10, scratch_dir=tmp_path / "b-rows"), path=tmp_path / "b")
    beside.extend(make_queries(2))  # a scratch_dir outside path (even with path's name as a prefix) is fine
    assert _equal(PreferenceBuffer(10, path=tmp_path / "b")[:], beside[:])


# -- the write checks' and the store's every refusal, whole, with nothing stored lost ---------------------
def _without(*keys):
    return lambda q: q.exclude(*keys)


def _setting(key, value):
    return lambda q: q.set(key, value)


def _both_rewards(first, second):
    return lambda q: q.set(("segment_0", "env_reward"), first).set(("segment_1", "env_reward"), second)


REFUSED_WRITES = [  # (what is wrong with 3 queries, error, the whole message)
    (
        _without(("segment_0", "observation")),
        KeyError,
        "queries lack the required entry ('segment_0', 'observation').",
    ),
    (_without(("segment_1", "action")), KeyError, "queries lack the required entry ('segment_1', 'action')."),
    (_without("preference"), KeyError, "queries lack the required entry 'preference'."),
    (
        _setting(("segment_0", "action"), torch.zeros(3, 6)),
        ValueError,
        "('segment_0', 'action') must be [N, T, action_dim], got shape (3, 6).",
    ),
    (
        _both_rewards(torch.zeros(3, 6, dtype=torch.int64), torch.zeros(3, 6)),
        TypeError,
        "('segment_0', 'env_reward') must be a floating-point tensor, got dtype torch.int64.",
    ),
    (
        _both_rewards(torch.zeros(3, 6), torch.zeros(3, 5)),
        ValueError,
        "('segment_1', 'env_reward') must be [N, T] = [3, 6], got shape (3, 5).",
    ),
    (
        _setting(("segment_1", "env_reward"), torch.zeros(3, 6)),
        KeyError,
        "env_reward must be given for both segments or for neither.",
    ),
    (
        _without(("segment_0", "explanation")),
        KeyError,
        "explanation must be given for both segments or for neither.",
    ),
    (_setting("preference", torch.zeros(3, 1)), ValueError, "'preference' must be [N] = [3], got shape (3, 1)."),
]


@pytest.mark.parametrize("mutate, error, message", REFUSED_WRITES, ids=[c[2][:40] for c in REFUSED_WRITES])
def test_a_refused_write_gets_its_whole_message_and_stores_nothing(tmp_path, mutate, error, message):
    buf = PreferenceBuffer(10, path=tmp_path / "b")
    good = make_queries(2, seed=5)
    buf.extend(good)
    before = snapshot(tmp_path / "b")
    with pytest.raises(error) as raised:
        buf.extend(mutate(make_queries(3)))
    assert raised.value.args[0] == message
    assert len(buf) == 2 and _equal(buf[:], good) and snapshot(tmp_path / "b") == before


def test_the_refused_preferences_are_listed_up_to_five():
    buf = PreferenceBuffer(10)
    q = make_queries(7)
    q["preference"] = torch.tensor([0.25, 0.75, 2.0, 3.0, 4.0, 5.0, 6.0])
    with pytest.raises(ValueError) as raised:
        buf.extend(q)
    assert (
        str(raised.value)
        == "'preference' must be 0, 0.5 or 1 (P(segment_1 ≻ segment_0)), got [0.25, 0.75, 2.0, 3.0, 4.0]."
    )
    assert len(buf) == 0


def test_a_missing_entry_under_renamed_keys_names_the_buffer_keys():
    keys = PreferenceKeys(segment_0="left", segment_1="right", observation="obs", preference="label")
    buf = PreferenceBuffer(10, keys=keys)
    q = PreferenceKeys().rename(make_queries(2), keys)
    buf.extend(q)
    with pytest.raises(KeyError) as raised:
        buf.extend(q.exclude(("right", "obs")))
    assert raised.value.args[0] == f"queries lack the required entry ('right', 'obs') (the buffer's keys are {keys})."
    with pytest.raises(KeyError) as raised:
        buf.extend(make_queries(2))  # the canonical names are not this buffer's
    assert raised.value.args[0] == f"queries lack the required entry ('left', 'obs') (the buffer's keys are {keys})."
    assert len(buf) == 2


def test_every_float_entry_is_stored_as_float32():
    q = make_queries(3, env_reward=True)
    for key in q.keys(True, True):
        if q[key].is_floating_point():
            q[key] = q[key].double() if key == "preference" else q[key].double() / 3  # rounded once, to float32
    buf = PreferenceBuffer(5)
    buf.extend(q)
    stored = buf[:]
    floats = [k for k in q.keys(True, True) if q[k].is_floating_point()]
    assert len(floats) == 7  # the preference and each segment's observation, action and env_reward
    for key in floats:
        assert stored[key].dtype == torch.float32 and torch.equal(stored[key], q[key].float()), key


def test_load_refuses_bad_arguments_before_reading_and_keeps_the_schema(tmp_path):
    with pytest.raises(TypeError) as raised:
        PreferenceBuffer.load(tmp_path / "nothing here", keys="label")
    assert str(raised.value) == "keys must be a PreferenceKeys, got str."
    with pytest.raises(TypeError) as raised:
        PreferenceBuffer.load(tmp_path / "nothing here", device=1.5)
    assert str(raised.value) == "device must be a torch.device, a str or an int (or None), got 1.5."
    PreferenceBuffer(10, path=tmp_path / "b").extend(make_queries(2))
    loaded = PreferenceBuffer.load(tmp_path / "b")
    assert loaded.segment_length == 6
    with pytest.raises(ValueError) as raised:
        loaded.extend(make_queries(1, T=5))
    assert str(raised.value) == "queries do not match the buffer's schema; (stored, given): {'segment_length': (6, 5)}."
    assert len(loaded) == 2


def test_a_path_that_holds_no_store_is_refused_with_the_whole_message(tmp_path):
    from torchrl_annopref.data import PreferenceStoreError

    (tmp_path / "file").write_text("my notes")
    with pytest.raises(PreferenceStoreError) as raised:
        PreferenceBuffer(10, path=tmp_path / "file")
    assert str(raised.value) == _problem(tmp_path, "file", "is a file, not a PreferenceBuffer folder")
    folder = tmp_path / "folder"
    folder.mkdir()
    for name in "gfedcba":
        (folder / name).write_text(name)
    before = snapshot(folder)
    with pytest.raises(PreferenceStoreError) as raised:
        PreferenceBuffer.load(folder)
    assert str(raised.value) == _problem(
        folder,
        "preference_buffer.json",
        f"is missing, but {folder} holds ['a', 'b', 'c', 'd', 'e']: the store's index is gone",
    )
    assert snapshot(folder) == before and (tmp_path / "file").read_text() == "my notes"


def test_a_format_1_storage_that_tensordict_cannot_read_is_refused_by_name(tmp_path):
    from torchrl_annopref.data import PreferenceStoreError

    path = tmp_path / "b"
    write_format_1(path, make_queries(3), 10)
    index = path / "replay_buffer" / "storage" / "meta.json"
    entries = json.loads(index.read_text())
    del entries["_type"]  # every size still agrees; only TensorDict.load_memmap fails
    index.write_text(json.dumps(entries))
    before = snapshot(path)
    with pytest.raises(PreferenceStoreError) as raised:
        PreferenceBuffer(10, path=path)
    assert str(raised.value) == _problem(path, "replay_buffer/storage", "cannot be read (KeyError: '_type')")
    assert snapshot(path) == before


def test_a_leftover_that_cannot_be_removed_does_not_fail_a_committed_save(tmp_path):
    path = tmp_path / "b"
    buf = PreferenceBuffer(10, path=path)
    buf.extend(make_queries(2))
    (tmp_path / ".b.old").write_text("not a folder")  # named as format 1's copy; rmtree cannot remove it
    (tmp_path / ".b.tmp-0123456789ab").mkdir()  # a first save's folder, which can
    q = make_queries(3, seed=1)
    assert buf.extend(q).tolist() == [2, 3, 4]  # committed, so held in memory too
    assert len(buf) == 5 and _equal(PreferenceBuffer(10, path=path)[:], buf[:])
    assert sorted(p.name for p in tmp_path.iterdir()) == [".b.old", "b"]
