"""The preference buffer's API: a store of labelled queries (σ0, σ1, y, e0, e1) on a TorchRL storage.

What a write must hold is checked in ``_validation``; the folder a buffer is stored in is written and read
by ``_store`` (its files, checksums and what a crash at any point leaves: docs/label_store.md).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import ReplayBuffer, TensorStorage

from torchrl_annopref._utils import check_int
from torchrl_annopref.data._store import PreferenceStoreError, read_store, read_stored, write_store
from torchrl_annopref.data._validation import CANONICAL, checked_query_ids, checked_storage, validated
from torchrl_annopref.data.keys import PreferenceKeys, resolve_keys
from torchrl_annopref.device import DEVICE_TYPING, checked_device, to_device

__all__ = ["PreferenceBuffer", "PreferenceStoreError"]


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
        self._rb = ReplayBuffer(storage=checked_storage(capacity, storage, self.path))
        self._capacity = self._rb.storage.max_size
        self._schema: dict | None = None
        self._query_ids: list = []
        if self.path is not None:
            stored = read_store(self.path)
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
        queries, schema = validated(queries, self._schema, self._keys)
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
        return checked_query_ids(query_ids, n, self._query_ids)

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
            write_store(self.path, self._capacity, schema, everything, self._query_ids + ids)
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
        return CANONICAL.rename(self._rows(index), self._keys)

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
        rows, schema = validated(TensorDict(labels, batch_size=[len(ids)]), None, CANONICAL)
        named = [i for i in ids if i is not None]
        self._checked_ids(named, len(named))
        self._append(rows, schema, ids)

    def dumps(self, path: str | os.PathLike) -> None:
        """Writes the buffer to the folder ``path`` in the store's format, atomically and durably, as
        ``path=`` stores it (exact round trip with :meth:`loads` and :meth:`load`).

        A store already at ``path`` is replaced; an existing folder that holds something else is refused.
        """
        write_store(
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
        capacity, schema, rows, ids = read_stored(path)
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
        capacity, schema, rows, ids = read_stored(path)
        buffer = cls(
            capacity if storage is None else None, storage=storage, batch_size=batch_size, device=device, keys=keys
        )
        buffer._check_capacity(path, capacity)
        buffer._hold(schema, rows, ids)
        return buffer

    def __repr__(self) -> str:
        return f"{type(self).__name__}(len={len(self)}, capacity={self._capacity}, schema={self._schema})"
