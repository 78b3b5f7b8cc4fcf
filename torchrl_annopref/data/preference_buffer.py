"""Durable store of labelled queries (σ0, σ1, y, e0, e1) on a TorchRL storage.

The folder a buffer is stored in, its checksums and what a crash at any point leaves are
described in docs/label_store.md.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import shutil
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase, unravel_key
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorStorage

from torchrl_annopref._utils import check_int
from torchrl_annopref.data.durable import atomic_write, fsync_folder, write_file
from torchrl_annopref.data.keys import PreferenceKeys, resolve_keys
from torchrl_annopref.device import DEVICE_TYPING, checked_device, to_device

_CANONICAL = PreferenceKeys()  # the names rows are kept under, in the storage and on disk
_FORMAT_VERSION = 2
_META_FILE = "preference_buffer.json"
_DATA_RE = re.compile(r"^labels-(\d{8})\.pt$")
_V1_DIR = "replay_buffer"  # format 1 kept TorchRL's ReplayBuffer.dumps() layout here
_META_KEYS = {  # format 2's index: key -> allowed types
    "format": (int,),
    "capacity": (int,),
    "length": (int,),
    "schema": (dict, type(None)),
    "data": (str, type(None)),
    "data_bytes": (int,),
    "data_sha256": (str, type(None)),
    "meta_sha256": (str,),
}
_SCHEMA_KEYS = {"segment_length": int, "observation_dim": int, "action_dim": int, "env_reward": bool}


class PreferenceStoreError(ValueError):
    """A stored PreferenceBuffer that cannot be read as it was written: a missing, damaged or
    unknown file. The message names the file and what is wrong; nothing in the store is changed."""


class PreferenceBuffer:
    """Stores labelled queries as a TensorDict of batch ``[N]`` in a TorchRL storage.

    Each query holds, for ``i`` in ``{0, 1}``:

    ========================================  ============  ==============================
    key                                       shape, dtype  meaning
    ========================================  ============  ==============================
    ``("segment_i", "observation")``          [N, T, obs]   segment states (float32)
    ``("segment_i", "action")``               [N, T, act]   segment actions (float32)
    ``("segment_i", "explanation")``          [N, T] bool   steps the trainer marked
    ``("segment_i", "env_reward")``           [N, T]        true reward (optional)
    ``"annotated"``                           [N] bool      the query carries explanations
    ``"preference"``                          [N] float32   P(σ1 ≻ σ0) in {0, 0.5, 1}
    ========================================  ============  ==============================

    (the default names: ``keys`` renames them, see below) and, beside the TensorDict, an optional query id (:attr:`query_ids`): the labelling
    app's id of a human label, by which a label is stored at most once.

    The first write fixes the schema (T, obs, act and whether ``env_reward``
    is kept); later writes must match it. A query written without
    explanations gets all-False masks and ``annotated=False``; one written
    with explanations but no ``"annotated"`` entry counts as annotated.

    Every write is validated as a whole before anything is stored: a refused
    write raises a :class:`ValueError`, :class:`KeyError` or :class:`TypeError`
    naming the field and leaves the buffer unchanged. Labels are expensive, so
    a write that would exceed ``capacity`` is refused rather than overwriting
    old labels, and :meth:`loads` and :meth:`load_state_dict` only fill an empty buffer.

    Reading follows :class:`~torchrl.data.ReplayBuffer`: :meth:`sample` draws a batch with
    replacement, of the constructor's ``batch_size`` unless given one. Iterating the buffer
    (``for batch in buffer``) is one shuffled epoch, ``iterate()``: every stored query once, in
    minibatches of ``batch_size`` (the last may be smaller), as a ``ReplayBuffer`` with a
    ``SamplerWithoutReplacement(drop_last=False)`` iterates. :meth:`state_dict` and :meth:`dumps`
    hold the labels and their query ids; ``batch_size`` and ``device`` say how the buffer is
    read and are not stored.

    Args:
        capacity: maximum number of queries. It may be left out when ``storage`` is given
            (its ``max_size``); given with it, the two must agree.

    Keyword Args:
        keys: the names of the entries of a query (:class:`~torchrl_annopref.PreferenceKeys`):
            :meth:`extend` reads them and every read (indexing, :meth:`sample`, :meth:`iterate`)
            returns them. Default ``PreferenceKeys()``, the names above. The rows are kept in
            :attr:`storage`, in the folder at ``path``, in :meth:`state_dict` and :meth:`dumps`
            under the canonical names whatever ``keys`` is, so a store written with one schema is
            read with another (docs/keys.md).
        storage: the TorchRL storage the rows are kept in: an empty, not yet initialised
            :class:`~torchrl.data.TensorStorage` on the CPU, e.g. a
            :class:`~torchrl.data.LazyMemmapStorage` to keep them in memory-mapped files
            rather than in RAM. It is written only through this buffer. Default:
            ``LazyTensorStorage(capacity)``. Any other storage is refused by name, and so is one
            whose files would lie inside ``path`` (the store's folder holds only its own files).
        batch_size: the size of the batches of :meth:`sample` and :meth:`iterate` when they
            are given none, and of the minibatches of ``iter(buffer)``. Default ``None``: they
            must be given one, and iterating the buffer raises.
        device: where :meth:`sample` and :meth:`iterate` put their batches, e.g. the reward
            model's device, so a training loop moves nothing. The labels themselves are kept
            on the CPU (and on disk with ``path``) whatever ``device`` is: indexing
            (``buffer[i]``) reads them there, and :meth:`extend` takes queries on any device.
            Default ``None``: batches on the CPU.
        path: if given, every write is stored in the folder ``path`` before
            :meth:`extend` returns (atomically and durably: a crash at any point
            leaves the last complete copy, which opening ``path`` again reads), so
            no acknowledged label is lost. A buffer stored at ``path`` is loaded,
            checksums and values checked: a damaged store raises
            :class:`PreferenceStoreError` naming the file, and is left as it is.
            ``storage`` keeps the rows in memory (or memory-mapped files); ``path`` makes them durable.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_annopref import PreferenceBuffer
        >>> segment = {"observation": torch.randn(40, 50, 3), "action": torch.randn(40, 50, 1),
        ...            "explanation": torch.rand(40, 50) < 0.1}
        >>> queries = TensorDict({"segment_0": segment, "segment_1": segment, "annotated": torch.ones(40, dtype=torch.bool),
        ...                       "preference": torch.ones(40)}, [40])
        >>> buf = PreferenceBuffer(100, batch_size=32)
        >>> buf.extend(queries).shape                # the stored rows
        torch.Size([40])
        >>> buf.sample()["segment_0", "observation"].shape  # the default batch size
        torch.Size([32, 50, 3])
        >>> buf.sample(8, generator=torch.Generator().manual_seed(0)).shape
        torch.Size([8])
        >>> [len(minibatch) for minibatch in buf]    # one shuffled epoch, as buf.iterate()
        [32, 8]
        >>> [len(minibatch) for minibatch in buf.iterate(16, shuffle=False)]
        [16, 16, 8]

        Another TorchRL storage, and a copy through the state dict:

        >>> from torchrl.data import LazyMemmapStorage
        >>> on_memmap = PreferenceBuffer(storage=LazyMemmapStorage(100))
        >>> on_memmap.load_state_dict(buf.state_dict())
        >>> len(on_memmap), on_memmap.capacity, type(on_memmap.storage).__name__
        (40, 100, 'LazyMemmapStorage')

        Batches on the reward model's device (here the CPU; ``"cuda"`` on a GPU machine):

        >>> on_device = PreferenceBuffer(100, device="cpu")
        >>> _ = on_device.extend(queries)
        >>> on_device.sample(8).device
        device(type='cpu')

        Stored in a folder, with query ids:

        >>> import tempfile
        >>> path = tempfile.mkdtemp() + "/labels"
        >>> stored = PreferenceBuffer(100, path=path)
        >>> stored.extend(queries[:2], query_ids=["q-a", "q-b"]).tolist()
        [0, 1]
        >>> again = PreferenceBuffer(100, path=path)  # e.g. after a restart
        >>> len(again), again.query_ids
        (2, ['q-a', 'q-b'])
        >>> copy = tempfile.mkdtemp() + "/copy"
        >>> again.dumps(copy)                        # the same format, elsewhere
        >>> restored = PreferenceBuffer(100)
        >>> restored.loads(copy)
        >>> restored.query_ids
        ['q-a', 'q-b']
    """

    def __init__(
        self,
        capacity: int | None = None,
        *,
        storage: TensorStorage | None = None,
        batch_size: int | None = None,
        path: str | os.PathLike | None = None,
        device: DEVICE_TYPING | None = None,
        keys: PreferenceKeys | None = None,
    ):
        self._keys = resolve_keys(keys)
        self._device = checked_device(device, "device")
        if batch_size is not None:
            check_int("batch_size", batch_size)
        self._batch_size = batch_size
        self.path = None if path is None else Path(path)
        self._rb = ReplayBuffer(storage=_checked_storage(capacity, storage, self.path))
        self._capacity = self._rb.storage.max_size
        self._schema: dict | None = None
        self._query_ids: list = []
        if self.path is not None:
            stored = _read_store(self.path)
            if stored is not None:
                self._check_capacity(self.path, stored[0])
                self._hold(*stored[1:])

    # -- size ------------------------------------------------------------------
    @property
    def capacity(self) -> int:
        return self._capacity

    def __len__(self) -> int:
        return len(self._rb)

    @property
    def keys(self) -> PreferenceKeys:
        """The names of the entries :meth:`extend` reads and the reads return."""
        return self._keys

    @property
    def storage(self) -> TensorStorage:
        """The TorchRL storage holding the rows, under the canonical names (read it; write through :meth:`extend`)."""
        return self._rb.storage

    @property
    def batch_size(self) -> int | None:
        """The default size of :meth:`sample`'s and :meth:`iterate`'s batches (``None``: none)."""
        return self._batch_size

    @property
    def device(self) -> torch.device | None:
        """The device of the batches :meth:`sample` and :meth:`iterate` return (``None``: the CPU)."""
        return self._device

    @property
    def segment_length(self) -> int | None:
        return None if self._schema is None else self._schema["segment_length"]

    @property
    def num_annotated(self) -> int:
        return int(self._rows(slice(None))["annotated"].sum()) if len(self) else 0

    @property
    def query_ids(self) -> list[str | None]:
        """The query id of each stored row (``None`` where none was given), in row order."""
        return list(self._query_ids)

    # -- writing ---------------------------------------------------------------
    def extend(self, queries: TensorDictBase, *, query_ids: Sequence[str] | None = None) -> torch.Tensor:
        """Validates and appends ``queries`` (batch ``[n]``); returns their indices ``[n]``.

        ``query_ids`` (``n`` distinct non-empty strings) are stored with the rows; an id the
        buffer already holds is refused, so a label is never stored twice. With ``path``
        set the new copy is on disk when this returns; if writing it fails, the buffer
        (in memory and on disk) is unchanged.
        """
        queries, schema = _validated(queries, self._schema, self._keys)
        ids = self._checked_ids(query_ids, queries.shape[0])
        return self._append(queries, schema, ids)

    def add(self, query: TensorDictBase, *, query_id: str | None = None) -> int:
        """Validates and appends one ``query`` (batch ``[]``); returns its index.

        :meth:`extend` of that one query (the same checks, refusals and, with ``path``, the
        same durable write before returning), as TorchRL's buffers pair ``add`` with ``extend``.
        ``query_id`` is its id (a non-empty string the buffer does not hold yet).

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl_annopref import PreferenceBuffer
            >>> segment = {"observation": torch.randn(50, 3), "action": torch.randn(50, 1)}
            >>> query = TensorDict({"segment_0": segment, "segment_1": segment, "preference": torch.tensor(1.0)}, [])
            >>> buf = PreferenceBuffer(10)
            >>> buf.add(query, query_id="q-a"), buf.add(query)
            (0, 1)
            >>> len(buf), buf.query_ids
            (2, ['q-a', None])
        """
        if not isinstance(query, TensorDictBase):
            raise TypeError(f"query must be a TensorDict, got {type(query).__name__}.")
        if query.batch_dims != 0:
            raise ValueError(
                f"add takes one query, batch_size [], got batch_size {tuple(query.batch_size)}; "
                "store a batch [N] of queries with extend."
            )
        query_ids = None if query_id is None else [query_id]
        return int(self.extend(query.unsqueeze(0), query_ids=query_ids)[0])

    def _checked_ids(self, query_ids, n: int) -> list:
        if query_ids is None:
            return [None] * n
        if isinstance(query_ids, str):
            raise TypeError("query_ids must be a sequence of strings, got one string.")
        ids = list(query_ids)
        if len(ids) != n:
            raise ValueError(f"query_ids must give one id per query ({n}), got {len(ids)}.")
        bad = [i for i in ids if not isinstance(i, str) or not i]
        if bad:
            raise TypeError(f"query_ids must be non-empty strings, got {bad[0]!r}.")
        if len(set(ids)) != n:
            raise ValueError(f"query_ids repeat {sorted({i for i in ids if ids.count(i) > 1})[:3]}.")
        stored = set(ids).intersection(self._query_ids)
        if stored:
            raise ValueError(f"queries {sorted(stored)[:3]} are already stored: a label is stored once.")
        return ids

    def _append(self, rows: TensorDictBase, schema: dict | None, ids: list) -> torch.Tensor:
        """Stores validated ``rows`` and their ``ids``: on disk first (with ``path``), then in memory."""
        n = rows.shape[0]
        if len(self) + n > self._capacity:
            raise ValueError(
                f"PreferenceBuffer is full: {len(self)} of {self._capacity} queries stored, "
                f"cannot add {n} more. Create a larger buffer."
            )
        if self.path is not None:  # on disk first: memory never holds a label the store lacks
            everything = torch.cat([self._rows(slice(None)), rows]) if len(self) else rows
            _write_store(self.path, self._capacity, schema, everything, self._query_ids + ids)
        start = len(self)
        self._hold(schema, rows, ids)
        return torch.arange(start, start + n)

    def _hold(self, schema: dict | None, rows: TensorDictBase | None, ids: list) -> None:
        """Appends ``rows`` in memory only: they are stored already, or there is no ``path``."""
        if rows is not None:
            self._rb.extend(rows)
            self._schema = schema
            self._query_ids = self._query_ids + ids

    def _check_capacity(self, path, capacity: int) -> None:
        if capacity != self._capacity:
            raise ValueError(
                f"the PreferenceBuffer at {path} has capacity {capacity}, "
                f"not {self._capacity}; pass the stored capacity or another path."
            )

    def _check_empty(self, operation: str) -> None:
        if len(self):
            raise RuntimeError(
                f"{operation} would replace the {len(self)} labels this PreferenceBuffer holds, and labels "
                f"are never overwritten: {operation} into an empty buffer."
            )

    # -- reading ---------------------------------------------------------------
    def __getitem__(self, index) -> TensorDictBase:
        return _CANONICAL.rename(self._rows(index), self._keys)

    def _rows(self, index) -> TensorDictBase:
        """The stored rows ``index`` under the canonical names."""
        if isinstance(index, slice):
            index = torch.arange(len(self))[index]
        return self._rb[index]

    def sample(self, batch_size: int | None = None, *, generator: torch.Generator | None = None) -> TensorDictBase:
        """``batch_size`` queries (default: the constructor's) drawn uniformly with replacement, on :attr:`device`."""
        batch_size = self._resolved_batch_size(batch_size)
        if len(self) == 0:
            raise RuntimeError("cannot sample from an empty PreferenceBuffer.")
        index = torch.randint(len(self), (batch_size,), generator=generator)
        return self._batch(index)

    def iterate(
        self,
        batch_size: int | None = None,
        *,
        shuffle: bool = True,
        generator: torch.Generator | None = None,
    ) -> Iterator[TensorDictBase]:
        """One epoch over the stored queries in minibatches of ``batch_size`` (default: the constructor's;
        the last may be smaller), on :attr:`device`. The order is drawn when this is called."""
        batch_size = self._resolved_batch_size(batch_size)
        order = torch.randperm(len(self), generator=generator) if shuffle else torch.arange(len(self))
        return (self._batch(order[start : start + batch_size]) for start in range(0, len(order), batch_size))

    def __iter__(self) -> Iterator[TensorDictBase]:
        """``iterate()``: one shuffled epoch in minibatches of the constructor's ``batch_size``."""
        return self.iterate()

    def _resolved_batch_size(self, batch_size: int | None) -> int:
        if batch_size is None:
            if self._batch_size is None:
                raise RuntimeError(
                    "this PreferenceBuffer has no batch_size: pass one to sample() or iterate(), or build "
                    "it with PreferenceBuffer(..., batch_size=...) (which iterating the buffer needs)."
                )
            return self._batch_size
        check_int("batch_size", batch_size)
        return batch_size

    def _batch(self, index: torch.Tensor) -> TensorDictBase:
        """The stored rows ``index`` as a batch on :attr:`device`."""
        rows = self[index]
        return rows if self._device is None else to_device(rows, self._device)

    # -- state and persistence -------------------------------------------------
    def state_dict(self) -> dict:
        """The stored labels: ``{"capacity": int, "labels": nested dict of CPU tensors [N, ...] (None while
        empty), "query_ids": [N] str or None}``; plain types, so ``torch.load(weights_only=True)`` reads it."""
        return {
            "capacity": self._capacity,
            "labels": self._rows(slice(None)).to_dict() if len(self) else None,
            "query_ids": list(self._query_ids),
        }

    def load_state_dict(self, state_dict: dict) -> None:
        """Fills this empty buffer with a :meth:`state_dict`'s labels, validated as :meth:`extend` validates
        queries (and stored at ``path`` first, if set). The capacities must agree."""
        self._check_empty("load_state_dict")
        if not isinstance(state_dict, dict) or set(state_dict) != {"capacity", "labels", "query_ids"}:
            raise ValueError(
                "state_dict must be a PreferenceBuffer.state_dict(): a dict of 'capacity', 'labels' "
                f"and 'query_ids', got {sorted(state_dict) if isinstance(state_dict, dict) else state_dict!r}."
            )
        if state_dict["capacity"] != self._capacity:
            raise ValueError(
                f"the state_dict is of a PreferenceBuffer of capacity {state_dict['capacity']!r}, "
                f"not {self._capacity}; load it into a buffer of that capacity."
            )
        labels, ids = state_dict["labels"], state_dict["query_ids"]
        if not isinstance(ids, list) or (labels is None) != (len(ids) == 0):
            raise ValueError(
                "the state_dict's query_ids must be a list of one id (a string or None) per row of its labels."
            )
        if labels is None:
            return
        rows, schema = _validated(TensorDict(labels, batch_size=[len(ids)]), None, _CANONICAL)
        named = [i for i in ids if i is not None]
        self._checked_ids(named, len(named))
        self._append(rows, schema, ids)

    def dumps(self, path: str | os.PathLike) -> None:
        """Writes the buffer to the folder ``path`` in the store's format, atomically and durably, as
        ``path=`` stores it (exact round trip with :meth:`loads` and :meth:`load`).

        A store already at ``path`` is replaced; an existing folder that holds something else is refused.
        """
        _write_store(
            Path(path),
            self._capacity,
            self._schema,
            self._rows(slice(None)) if len(self) else None,
            list(self._query_ids),
        )

    def save(self, path: str | os.PathLike) -> None:
        """Alias of :meth:`dumps`."""
        self.dumps(path)

    def loads(self, path: str | os.PathLike) -> None:
        """Fills this empty buffer with the store at ``path`` (written by :meth:`dumps` or ``path=``), checked as
        opening a store is; the capacities must agree. With ``path`` set, the labels are stored there first.

        Raises :class:`FileNotFoundError` if nothing is stored at ``path`` and
        :class:`PreferenceStoreError` if what is stored there is damaged.
        """
        self._check_empty("loads")
        capacity, schema, rows, ids = _stored(path)
        self._check_capacity(path, capacity)
        if rows is not None:
            self._append(rows, schema, ids)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        *,
        storage: TensorStorage | None = None,
        batch_size: int | None = None,
        device: DEVICE_TYPING | None = None,
        keys: PreferenceKeys | None = None,
    ) -> PreferenceBuffer:
        """A new buffer holding the store at ``path`` (checked as ``path=`` is), of the stored capacity;
        later writes are not saved (unlike ``path=``). ``storage``, ``batch_size``, ``device`` and ``keys``
        are the constructor's. Raises as :meth:`loads`.
        """
        checked_device(device, "device")  # refused before anything is read
        resolve_keys(keys)
        capacity, schema, rows, ids = _stored(path)
        buffer = cls(
            capacity if storage is None else None, storage=storage, batch_size=batch_size, device=device, keys=keys
        )
        buffer._check_capacity(path, capacity)
        buffer._hold(schema, rows, ids)
        return buffer

    def __repr__(self) -> str:
        return f"{type(self).__name__}(len={len(self)}, capacity={self._capacity}, schema={self._schema})"


def _checked_storage(capacity: int | None, storage: TensorStorage | None, path: Path | None) -> TensorStorage:
    """``storage``, or a new ``LazyTensorStorage(capacity)``; refuses one a PreferenceBuffer cannot keep its labels in."""
    if capacity is not None:
        check_int("capacity", capacity)
    if storage is None:
        if capacity is None:
            raise TypeError("PreferenceBuffer needs a capacity or a storage.")
        return LazyTensorStorage(capacity)
    name = type(storage).__name__
    if not isinstance(storage, TensorStorage):
        raise TypeError(
            f"storage must be a TorchRL TensorStorage (such as LazyTensorStorage or LazyMemmapStorage), "
            f"got {name}: the labels are stored as one TensorDict of fixed shapes."
        )
    if storage.initialized or len(storage):
        raise ValueError(
            f"storage must be empty and not initialised (a lazy storage), got a {name} holding "
            f"{len(storage)} rows: a PreferenceBuffer holds only the labels it checked."
        )
    if storage.ndim != 1:
        raise ValueError(f"storage must have ndim=1 (queries are [N]), got a {name} with ndim={storage.ndim}.")
    if str(storage.device) not in ("cpu", "auto"):
        raise ValueError(
            f"storage must keep its rows on the CPU, got a {name} on {storage.device}: labels are "
            "stored on the CPU; device= puts the batches of sample() and iterate() on another device."
        )
    check_int("the storage's max_size", storage.max_size)
    if capacity is not None and capacity != storage.max_size:
        raise ValueError(f"capacity {capacity} and the {name}'s max_size {storage.max_size} differ: give one of them.")
    scratch = getattr(storage, "scratch_dir", None)
    if path is not None and scratch is not None:
        folder, scratch = Path(os.path.realpath(path)), Path(os.path.realpath(scratch))
        if scratch == folder or folder in scratch.parents:
            raise ValueError(
                f"the {name}'s scratch_dir {scratch} is inside path {folder}: its files, written in place, "
                "are not part of the store's commit; give a scratch_dir outside path."
            )
    return storage


def _stored(path: str | os.PathLike) -> tuple[int, dict | None, TensorDictBase | None, list]:
    """The store at ``path`` as :func:`_read_store` reads it; a missing one is an error."""
    stored = _read_store(Path(path))
    if stored is None:
        raise FileNotFoundError(f"no PreferenceBuffer at {path} (no {_META_FILE}).")
    return stored


# -- the stored folder (docs/label_store.md) -----------------------------------------------
# Format 2: PATH/preference_buffer.json (the index: capacity, schema, length, the data file's
# name, size and sha256, and its own sha256) and PATH/labels-NNNNNNNN.pt (the rows and their
# query ids, one torch.save'd dict). A save writes the next data file, then replaces the index:
# that rename is the commit. The first save builds the folder beside PATH and renames it in.
def _write_store(path: Path, capacity: int, schema: dict | None, rows: TensorDictBase | None, query_ids: list) -> None:
    path = Path(os.path.abspath(path))
    in_place = (path / _META_FILE).exists()
    if not in_place and path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise ValueError(
            f"{path} exists and holds no PreferenceBuffer ({_META_FILE} is missing): "
            "refusing to write over it; give another path."
        )
    blob, name = b"", None
    if rows is not None:
        buffer = io.BytesIO()
        tensors = {"/".join(_as_tuple(k)): v.contiguous() for k, v in rows.items(True, True)}
        torch.save({"tensors": tensors, "query_ids": query_ids}, buffer)
        blob = buffer.getvalue()
        generations = [int(m[1]) for m in map(_DATA_RE.match, os.listdir(path) if in_place else []) if m]
        name = f"labels-{max(generations, default=0) + 1:08d}.pt"
    meta = {
        "format": _FORMAT_VERSION,
        "capacity": capacity,
        "length": len(query_ids),
        "schema": schema,
        "data": name,
        "data_bytes": len(blob),
        "data_sha256": hashlib.sha256(blob).hexdigest() if name else None,
    }
    meta["meta_sha256"] = _meta_digest(meta)
    meta_bytes = json.dumps(meta, indent=1).encode()
    if in_place:
        if name is not None:
            write_file(path / name, blob)  # fsynced: the index never names bytes that are not on disk
        atomic_write(path / _META_FILE, meta_bytes)  # the commit
        for entry in os.listdir(path):  # the copy it replaced, and a format-1 store it upgraded
            if _DATA_RE.match(entry) and entry != name:
                os.unlink(path / entry)
            elif entry == _V1_DIR:
                shutil.rmtree(path / entry)
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:12]}")
        tmp.mkdir()  # with the user's umask, unlike mkdtemp's private 0700
        if name is not None:
            write_file(tmp / name, blob)
        write_file(tmp / _META_FILE, meta_bytes)
        fsync_folder(tmp)
        os.replace(tmp, path)  # the commit: PATH appears complete (an empty folder there is replaced)
        fsync_folder(path.parent)
    _remove_leftovers_beside(path)


def _remove_leftovers_beside(path: Path) -> None:
    """Removes what crashed saves left beside ``path``: first-save folders (``.NAME.tmp-*``) and format 1's
    copies (``.NAME.old``, ``.NAME.XXXXXXXX``); only called once a complete copy is committed at ``path``."""
    leftover = re.compile(rf"^\.{re.escape(path.name)}\.(old|tmp-[0-9a-f]{{12}}|[a-z0-9_]{{8}})$")
    for entry in os.listdir(path.parent):
        if leftover.match(entry):
            shutil.rmtree(path.parent / entry, ignore_errors=True)


def _read_store(path: Path) -> tuple[int, dict | None, TensorDictBase | None, list] | None:
    """``(capacity, schema, rows, query_ids)`` of the store at ``path``, checked; ``None`` if nothing is stored."""
    path = Path(os.path.abspath(path))
    folder = path
    if not (path / _META_FILE).exists():
        if not path.exists():
            folder = path.with_name(f".{path.name}.old")  # format 1, killed between its two renames
            if not (folder / _META_FILE).exists():
                return None
        elif not path.is_dir():
            raise _damaged(path, "is a file, not a PreferenceBuffer folder")
        elif any(path.iterdir()):
            raise _damaged(
                path / _META_FILE,
                f"is missing, but {path} holds {sorted(os.listdir(path))[:5]}: the store's index is gone",
            )
        else:
            return None  # an empty folder: nothing stored yet
    meta = _read_meta(folder / _META_FILE)
    rows, query_ids = (_read_v1 if meta["format"] == 1 else _read_v2)(folder, meta)
    return meta["capacity"], meta["schema"], rows, query_ids


def _read_meta(file: Path) -> dict:
    try:
        meta = json.loads(file.read_bytes())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _damaged(file, f"is not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise _damaged(file, f"holds a JSON {type(meta).__name__}, not an object")
    version = meta.get("format")
    if version not in (1, 2) or isinstance(version, bool):
        raise _damaged(
            file,
            f"has format {version!r}; this version of torchrl-annopref reads formats 1 and 2 "
            "(was it written by a newer one?)",
        )
    if version == 2:
        if meta.get("meta_sha256") != _meta_digest(meta):
            raise _damaged(file, "does not match its own sha256 (meta_sha256): it was changed after it was written")
        keys = _META_KEYS
    else:
        keys = {k: _META_KEYS[k] for k in ("format", "capacity", "length", "schema")}
    for key, types in keys.items():
        if key not in meta:
            raise _damaged(file, f"lacks {key!r}")
        if not isinstance(meta[key], types) or isinstance(meta[key], bool):
            raise _damaged(file, f"has {key}={meta[key]!r}, expected {' or '.join(t.__name__ for t in types)}")
    capacity, length, schema = meta["capacity"], meta["length"], meta["schema"]
    if capacity < 1 or not 0 <= length <= capacity:
        raise _damaged(file, f"records length {length} and capacity {capacity}")
    if (schema is None) != (length == 0):
        raise _damaged(file, f"records {length} rows but {'no' if schema is None else 'a'} schema")
    if schema is not None and (
        set(schema) != set(_SCHEMA_KEYS)
        or not all(type(schema[k]) is t and (t is bool or schema[k] > 0) for k, t in _SCHEMA_KEYS.items())
    ):
        raise _damaged(
            file,
            f"has the schema {schema}, expected positive ints "
            f"{sorted(k for k, t in _SCHEMA_KEYS.items() if t is int)} and a bool env_reward",
        )
    data = meta.get("data")
    if version == 2 and ((data is None) != (length == 0) or (data is not None and not _DATA_RE.match(data))):
        raise _damaged(file, f"names the data file {data!r} for {length} rows")
    return meta


def _read_v2(folder: Path, meta: dict) -> tuple[TensorDictBase | None, list]:
    if meta["length"] == 0:
        return None, []
    file = folder / meta["data"]
    try:
        blob = file.read_bytes()
    except FileNotFoundError:
        raise _damaged(file, f"is missing ({_META_FILE} names it)") from None
    if len(blob) != meta["data_bytes"]:
        raise _damaged(
            file, f"is {len(blob)} bytes, {_META_FILE} records {meta['data_bytes']} (truncated or overwritten)"
        )
    if hashlib.sha256(blob).hexdigest() != meta["data_sha256"]:
        raise _damaged(file, f"does not match the sha256 in {_META_FILE}: its bytes changed after it was written")
    try:
        content = torch.load(io.BytesIO(blob), weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same damage
        raise _damaged(file, f"cannot be read by torch.load ({type(e).__name__})") from None
    if (
        not isinstance(content, dict)
        or set(content) != {"tensors", "query_ids"}
        or not isinstance(content["tensors"], dict)
    ):
        raise _damaged(file, "is not a PreferenceBuffer data file (expected a dict of 'tensors' and 'query_ids')")
    query_ids = content["query_ids"]
    if (
        not isinstance(query_ids, list)
        or len(query_ids) != meta["length"]
        or not all(i is None or (isinstance(i, str) and i) for i in query_ids)
    ):
        raise _damaged(file, f"holds query ids that are not {meta['length']} strings or None")
    named = [i for i in query_ids if i is not None]
    if len(set(named)) != len(named):
        raise _damaged(file, "holds a query id twice")
    return _checked_rows(file, content["tensors"], meta), query_ids


def _read_v1(folder: Path, meta: dict) -> tuple[TensorDictBase | None, list]:
    """Format 1 (TorchRL's ReplayBuffer.dumps() layout) has no checksums: file sizes and values are checked."""
    if meta["length"] == 0:
        return None, []
    storage = folder / _V1_DIR / "storage"
    for meta_file in sorted(storage.rglob("meta.json")):  # a short memmap file would load as zeros
        try:
            entries = json.loads(meta_file.read_bytes())
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise _damaged(meta_file, f"is not valid JSON ({e})") from None
        for key, spec in entries.items():
            if isinstance(spec, dict) and "shape" in spec:
                file = meta_file.parent / f"{key}.memmap"
                dtype = getattr(torch, str(spec.get("dtype")).removeprefix("torch."), None)
                if not isinstance(dtype, torch.dtype):
                    raise _damaged(meta_file, f"gives {key!r} the dtype {spec.get('dtype')!r}")
                expected = math.prod(spec["shape"]) * dtype.itemsize
                size = file.stat().st_size if file.exists() else None
                if size != expected:
                    raise _damaged(
                        file,
                        "is missing"
                        if size is None
                        else f"is {size} bytes, expected {expected} ({dtype} {spec['shape']}): truncated",
                    )
    try:
        stored = TensorDict.load_memmap(storage)
    except Exception as e:  # noqa: BLE001
        raise _damaged(storage, f"cannot be read ({type(e).__name__}: {e})") from None
    if stored.batch_dims != 1 or stored.shape[0] < meta["length"]:
        raise _damaged(storage, f"holds {tuple(stored.shape)} rows, {_META_FILE} records {meta['length']}")
    tensors = {"/".join(_as_tuple(k)): v.clone() for k, v in stored[: meta["length"]].items(True, True)}
    return _checked_rows(storage, tensors, meta), [None] * meta["length"]


def _checked_rows(file: Path, tensors: dict, meta: dict) -> TensorDictBase:
    """The stored rows as a TensorDict, refused unless exactly what :meth:`PreferenceBuffer.extend` would store."""
    schema, n = meta["schema"], meta["length"]
    expected = {"preference": torch.float32, "annotated": torch.bool}
    for seg in _CANONICAL.segments:
        expected.update(
            {f"{seg}/observation": torch.float32, f"{seg}/action": torch.float32, f"{seg}/explanation": torch.bool}
        )
        if schema["env_reward"]:
            expected[f"{seg}/env_reward"] = torch.float32
    if set(tensors) != set(expected):
        raise _damaged(file, f"holds the entries {sorted(tensors)}, expected {sorted(expected)}")
    rows = TensorDict({}, batch_size=[n])
    for key, dtype in expected.items():
        value = tensors[key]
        if not isinstance(value, torch.Tensor) or value.dtype != dtype:
            raise _damaged(file, f"holds {key!r} as {getattr(value, 'dtype', type(value).__name__)}, expected {dtype}")
        if value.ndim == 0 or value.shape[0] != n:
            raise _damaged(file, f"holds {key!r} with shape {tuple(value.shape)}, but {_META_FILE} records {n} rows")
        rows.set(tuple(key.split("/")), value)
    try:
        rows, _ = _validated(rows, schema, _CANONICAL)
    except (ValueError, KeyError, TypeError) as e:
        raise _damaged(file, f"holds values a PreferenceBuffer refuses: {e}") from None
    return rows


def _damaged(file: Path, problem: str) -> PreferenceStoreError:
    return PreferenceStoreError(
        f"{file} {problem.rstrip('.')}. The PreferenceBuffer was not loaded and nothing was changed: "
        "restore the file, or move the folder away to start a new store."
    )


def _meta_digest(meta: dict) -> str:
    content = {k: v for k, v in meta.items() if k != "meta_sha256"}
    return hashlib.sha256(json.dumps(content, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _as_tuple(key) -> tuple:
    return key if isinstance(key, tuple) else (key,)


def _validated(
    queries: TensorDictBase, stored_schema: dict | None, keys: PreferenceKeys
) -> tuple[TensorDictBase, dict]:
    """``queries`` (named by ``keys``) checked as a whole, in the stored layout (the canonical names), and
    their schema; raises naming the field."""
    if not isinstance(queries, TensorDictBase):
        raise TypeError(f"queries must be a TensorDict, got {type(queries).__name__}.")
    if queries.batch_dims != 1:
        raise ValueError(f"queries must have one batch dimension [N], got batch_size {tuple(queries.batch_size)}.")
    n = queries.shape[0]
    if n == 0:
        raise ValueError("queries is empty.")
    queries = to_device(queries, torch.device("cpu"))  # labels are stored on the CPU, whatever device they come from
    out = TensorDict({}, batch_size=[n])
    dims = []
    with_reward = []
    with_explanation = []
    for seg, root in zip(_CANONICAL.segments, keys.segments):
        given = {
            field: unravel_key((root, getattr(keys, field)))
            for field in ("observation", "action", "explanation", "env_reward")
        }
        obs = _get(queries, given["observation"], keys)
        act = _get(queries, given["action"], keys)
        for name, value in (("observation", obs), ("action", act)):
            key = given[name]
            _check_float(key, value)
            if value.ndim != 3:
                raise ValueError(f"{key} must be [N, T, {name}_dim], got shape {tuple(value.shape)}.")
            _check_finite(key, value)
            out[seg, name] = value.to(torch.float32)
        if obs.shape[1] != act.shape[1]:
            raise ValueError(f"{root}: observation has {obs.shape[1]} steps but action has {act.shape[1]}.")
        dims.append((obs.shape[1], obs.shape[2], act.shape[2]))
        key = given["explanation"]
        explanation = queries.get(key, None)
        with_explanation.append(explanation is not None)
        if explanation is None:
            explanation = torch.zeros(n, obs.shape[1], dtype=torch.bool)
        elif explanation.dtype != torch.bool:
            raise TypeError(f"{key} must be a bool mask, got dtype {explanation.dtype}.")
        elif tuple(explanation.shape) != (n, obs.shape[1]):
            raise ValueError(
                f"{key} must be [N, T] = [{n}, {obs.shape[1]}] "
                f"(one mark per segment step), got shape {tuple(explanation.shape)}."
            )
        out[seg, "explanation"] = explanation
        key = given["env_reward"]
        reward = queries.get(key, None)
        with_reward.append(reward is not None)
        if reward is not None:
            _check_float(key, reward)
            if tuple(reward.shape) != (n, obs.shape[1]):
                raise ValueError(f"{key} must be [N, T] = [{n}, {obs.shape[1]}], got shape {tuple(reward.shape)}.")
            _check_finite(key, reward)
            out[seg, "env_reward"] = reward.to(torch.float32)
    if dims[0] != dims[1]:
        raise ValueError(
            f"{keys.segment_0} and {keys.segment_1} must have the same (T, obs_dim, act_dim), got "
            f"{dims[0]} and {dims[1]}."
        )
    if with_reward[0] != with_reward[1]:
        raise KeyError(f"{keys.env_reward} must be given for both segments or for neither.")
    if with_explanation[0] != with_explanation[1]:
        raise KeyError(f"{keys.explanation} must be given for both segments or for neither.")

    preference = _get(queries, keys.preference, keys)
    _check_float(keys.preference, preference)
    if tuple(preference.shape) != (n,):
        raise ValueError(f"{keys.preference!r} must be [N] = [{n}], got shape {tuple(preference.shape)}.")
    _check_finite(keys.preference, preference)
    allowed = (preference == 0) | (preference == 0.5) | (preference == 1)
    if not allowed.all():
        bad = preference[~allowed][:5].tolist()
        raise ValueError(f"{keys.preference!r} must be 0, 0.5 or 1 (P(segment_1 ≻ segment_0)), got {bad}.")
    out["preference"] = preference.to(torch.float32)

    annotated = queries.get(keys.annotated, None)
    if annotated is None:
        annotated = torch.full((n,), with_explanation[0], dtype=torch.bool)
    elif annotated.dtype != torch.bool or tuple(annotated.shape) != (n,):
        raise TypeError(
            f"{keys.annotated!r} must be a bool tensor [N] = [{n}], got {annotated.dtype} {tuple(annotated.shape)}."
        )
    out["annotated"] = annotated

    T, obs_dim, act_dim = dims[0]
    schema = {
        "segment_length": T,
        "observation_dim": obs_dim,
        "action_dim": act_dim,
        "env_reward": with_reward[0],
    }
    if stored_schema is not None and schema != stored_schema:
        diff = {k: (stored_schema[k], schema[k]) for k in schema if schema[k] != stored_schema[k]}
        raise ValueError(f"queries do not match the buffer's schema; (stored, given): {diff}.")
    return out, schema


def _get(td: TensorDictBase, key, keys: PreferenceKeys):
    value = td.get(key, None)
    if value is None:
        hint = "" if keys == _CANONICAL else f" (the buffer's keys are {keys})"
        raise KeyError(f"queries lack the required entry {key!r}{hint}.")
    return value


def _check_float(key, value: torch.Tensor) -> None:
    if not torch.is_floating_point(value):
        raise TypeError(f"{key!r} must be a floating-point tensor, got dtype {value.dtype}.")


def _check_finite(key, value: torch.Tensor) -> None:
    if not torch.isfinite(value).all():
        raise ValueError(f"{key!r} contains NaN or inf.")
