"""Durable store of labelled queries (σ0, σ1, y, e0, e1) on a TorchRL storage."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer

SEGMENT_KEYS = ("segment_0", "segment_1")
_FORMAT_VERSION = 1
_META_FILE = "preference_buffer.json"
_RB_DIR = "replay_buffer"


class PreferenceBuffer:
    """Stores labelled queries as a TensorDict of batch ``[N]``.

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

    The first write fixes the schema (T, obs, act and whether ``env_reward``
    is kept); later writes must match it. A query written without
    explanations gets all-False masks and ``annotated=False``; one written
    with explanations but no ``"annotated"`` entry counts as annotated.

    Every write is validated as a whole before anything is stored: a refused
    write raises a :class:`ValueError`, :class:`KeyError` or :class:`TypeError`
    naming the field and leaves the buffer unchanged. Labels are expensive, so
    a write that would exceed ``capacity`` is refused rather than overwriting
    old labels.

    Args:
        capacity: maximum number of queries.

    Keyword Args:
        path: if given, the buffer is saved there after every write (atomically:
            a crash leaves the previous complete copy), so no label is lost.
            An existing buffer at ``path`` is loaded.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_annopref import PreferenceBuffer
        >>> segment = {"observation": torch.randn(40, 50, 3), "action": torch.randn(40, 50, 1),
        ...            "explanation": torch.rand(40, 50) < 0.1}
        >>> queries = TensorDict({"segment_0": segment, "segment_1": segment, "annotated": torch.ones(40, dtype=torch.bool),
        ...                       "preference": torch.ones(40)}, [40])
        >>> buf = PreferenceBuffer(100)
        >>> buf.extend(queries).shape                # the stored rows
        torch.Size([40])
        >>> buf.sample(32, generator=torch.Generator().manual_seed(0))["segment_0", "observation"].shape
        torch.Size([32, 50, 3])
        >>> [len(minibatch) for minibatch in buf.iterate(32)]  # one shuffled epoch
        [32, 8]
    """

    def __init__(self, capacity: int, *, path: str | os.PathLike | None = None):
        if not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity must be a positive int, got {capacity!r}.")
        self._capacity = capacity
        self._schema: dict | None = None
        self._rb = self._new_replay_buffer(capacity)
        self.path = None if path is None else Path(path)
        if self.path is not None and (self.path / _META_FILE).exists():
            self._restore(self.path)
            if self._capacity != capacity:
                raise ValueError(
                    f"the PreferenceBuffer at {self.path} has capacity {self._capacity}, "
                    f"not {capacity}; pass the stored capacity or another path."
                )

    @staticmethod
    def _new_replay_buffer(capacity: int) -> ReplayBuffer:
        return ReplayBuffer(storage=LazyTensorStorage(capacity))

    # -- size ------------------------------------------------------------------
    @property
    def capacity(self) -> int:
        return self._capacity

    def __len__(self) -> int:
        return len(self._rb)

    @property
    def segment_length(self) -> int | None:
        return None if self._schema is None else self._schema["segment_length"]

    @property
    def num_annotated(self) -> int:
        return int(self[:]["annotated"].sum()) if len(self) else 0

    # -- writing ---------------------------------------------------------------
    def extend(self, queries: TensorDictBase) -> torch.Tensor:
        """Validates and appends ``queries`` (batch ``[n]``); returns their indices ``[n]``."""
        queries, schema = self._validated(queries)
        if len(self) + queries.shape[0] > self._capacity:
            raise ValueError(
                f"PreferenceBuffer is full: {len(self)} of {self._capacity} queries stored, "
                f"cannot add {queries.shape[0]} more. Create a larger buffer."
            )
        start = len(self)
        self._rb.extend(queries)
        self._schema = schema
        if self.path is not None:
            self.save(self.path)
        return torch.arange(start, start + queries.shape[0])

    def _validated(self, queries: TensorDictBase) -> tuple[TensorDictBase, dict]:
        if not isinstance(queries, TensorDictBase):
            raise TypeError(f"queries must be a TensorDict, got {type(queries).__name__}.")
        if queries.batch_dims != 1:
            raise ValueError(
                f"queries must have one batch dimension [N], got batch_size {tuple(queries.batch_size)}."
            )
        n = queries.shape[0]
        if n == 0:
            raise ValueError("queries is empty.")
        out = TensorDict({}, batch_size=[n])
        dims = {}
        with_reward = []
        with_explanation = []
        for seg in SEGMENT_KEYS:
            obs = _get(queries, (seg, "observation"))
            act = _get(queries, (seg, "action"))
            for name, value in (("observation", obs), ("action", act)):
                key = (seg, name)
                _check_float(key, value)
                if value.ndim != 3:
                    raise ValueError(f"{key} must be [N, T, {name}_dim], got shape {tuple(value.shape)}.")
                _check_finite(key, value)
                out[key] = value.to(torch.float32)
            if obs.shape[1] != act.shape[1]:
                raise ValueError(
                    f"{seg}: observation has {obs.shape[1]} steps but action has {act.shape[1]}."
                )
            dims[seg] = (obs.shape[1], obs.shape[2], act.shape[2])
            explanation = queries.get((seg, "explanation"), None)
            with_explanation.append(explanation is not None)
            if explanation is None:
                explanation = torch.zeros(n, obs.shape[1], dtype=torch.bool)
            elif explanation.dtype != torch.bool:
                raise TypeError(
                    f"{(seg, 'explanation')} must be a bool mask, got dtype {explanation.dtype}."
                )
            elif tuple(explanation.shape) != (n, obs.shape[1]):
                raise ValueError(
                    f"{(seg, 'explanation')} must be [N, T] = [{n}, {obs.shape[1]}] "
                    f"(one mark per segment step), got shape {tuple(explanation.shape)}."
                )
            out[seg, "explanation"] = explanation
            reward = queries.get((seg, "env_reward"), None)
            with_reward.append(reward is not None)
            if reward is not None:
                key = (seg, "env_reward")
                _check_float(key, reward)
                if tuple(reward.shape) != (n, obs.shape[1]):
                    raise ValueError(
                        f"{key} must be [N, T] = [{n}, {obs.shape[1]}], got shape {tuple(reward.shape)}."
                    )
                _check_finite(key, reward)
                out[key] = reward.to(torch.float32)
        if dims["segment_0"] != dims["segment_1"]:
            raise ValueError(
                "segment_0 and segment_1 must have the same (T, obs_dim, act_dim), got "
                f"{dims['segment_0']} and {dims['segment_1']}."
            )
        if with_reward[0] != with_reward[1]:
            raise KeyError("env_reward must be given for both segments or for neither.")
        if with_explanation[0] != with_explanation[1]:
            raise KeyError("explanation must be given for both segments or for neither.")

        preference = _get(queries, "preference")
        _check_float("preference", preference)
        if tuple(preference.shape) != (n,):
            raise ValueError(f"'preference' must be [N] = [{n}], got shape {tuple(preference.shape)}.")
        _check_finite("preference", preference)
        allowed = (preference == 0) | (preference == 0.5) | (preference == 1)
        if not allowed.all():
            bad = preference[~allowed][:5].tolist()
            raise ValueError(f"'preference' must be 0, 0.5 or 1 (P(segment_1 ≻ segment_0)), got {bad}.")
        out["preference"] = preference.to(torch.float32)

        annotated = queries.get("annotated", None)
        if annotated is None:
            annotated = torch.full((n,), with_explanation[0], dtype=torch.bool)
        elif annotated.dtype != torch.bool or tuple(annotated.shape) != (n,):
            raise TypeError(
                f"'annotated' must be a bool tensor [N] = [{n}], got {annotated.dtype} {tuple(annotated.shape)}."
            )
        out["annotated"] = annotated

        T, obs_dim, act_dim = dims["segment_0"]
        schema = {
            "segment_length": T,
            "observation_dim": obs_dim,
            "action_dim": act_dim,
            "env_reward": with_reward[0],
        }
        if self._schema is not None and schema != self._schema:
            diff = {k: (self._schema[k], schema[k]) for k in schema if schema[k] != self._schema[k]}
            raise ValueError(
                f"queries do not match the buffer's schema; (stored, given): {diff}."
            )
        return out, schema

    # -- reading ---------------------------------------------------------------
    def __getitem__(self, index) -> TensorDictBase:
        if isinstance(index, slice):
            index = torch.arange(len(self))[index]
        return self._rb[index]

    def sample(self, batch_size: int, *, generator: torch.Generator | None = None) -> TensorDictBase:
        """``batch_size`` queries drawn uniformly with replacement."""
        if len(self) == 0:
            raise RuntimeError("cannot sample from an empty PreferenceBuffer.")
        index = torch.randint(len(self), (batch_size,), generator=generator)
        return self[index]

    def iterate(
        self,
        batch_size: int,
        *,
        shuffle: bool = True,
        generator: torch.Generator | None = None,
    ) -> Iterator[TensorDictBase]:
        """One epoch over the stored queries in minibatches of ``batch_size`` (the last may be smaller)."""
        order = torch.randperm(len(self), generator=generator) if shuffle else torch.arange(len(self))
        for start in range(0, len(self), batch_size):
            yield self[order[start : start + batch_size]]

    # -- persistence -----------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Writes the buffer to the folder ``path`` atomically (exact round trip with :meth:`load`)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
        meta = {"format": _FORMAT_VERSION, "capacity": self._capacity, "schema": self._schema, "length": len(self)}
        if len(self):
            self._rb.dumps(tmp / _RB_DIR)
        (tmp / _META_FILE).write_text(json.dumps(meta, indent=1))
        # Swap in the new copy; the old one is removed only once the new one is in place.
        old = path.with_name(f".{path.name}.old")
        if path.exists():
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)

    @classmethod
    def load(cls, path: str | os.PathLike) -> PreferenceBuffer:
        """Loads a buffer written by :meth:`save`; later writes are not saved unless ``path`` is set."""
        buffer = cls.__new__(cls)
        buffer.path = None
        buffer._restore(Path(path))
        return buffer

    def _restore(self, path: Path) -> None:
        if not (path / _META_FILE).exists() and path.with_name(f".{path.name}.old").exists():
            path = path.with_name(f".{path.name}.old")  # a crash between the two renames of save()
        meta_file = path / _META_FILE
        if not meta_file.exists():
            raise FileNotFoundError(f"no PreferenceBuffer at {path} (missing {_META_FILE}).")
        meta = json.loads(meta_file.read_text())
        if meta.get("format") != _FORMAT_VERSION:
            raise ValueError(f"{meta_file}: unsupported format {meta.get('format')!r}.")
        self._capacity = meta["capacity"]
        self._schema = meta["schema"]
        self._rb = self._new_replay_buffer(self._capacity)
        if meta["length"]:
            self._rb.loads(path / _RB_DIR)
        if len(self._rb) != meta["length"]:
            raise ValueError(f"{path}: expected {meta['length']} queries, found {len(self._rb)}.")

    def __repr__(self) -> str:
        return f"{type(self).__name__}(len={len(self)}, capacity={self._capacity}, schema={self._schema})"


def _get(td: TensorDictBase, key):
    value = td.get(key, None)
    if value is None:
        raise KeyError(f"queries lack the required entry {key!r}.")
    return value


def _check_float(key, value: torch.Tensor) -> None:
    if not torch.is_floating_point(value):
        raise TypeError(f"{key!r} must be a floating-point tensor, got dtype {value.dtype}.")


def _check_finite(key, value: torch.Tensor) -> None:
    if not torch.isfinite(value).all():
        raise ValueError(f"{key!r} contains NaN or inf.")
