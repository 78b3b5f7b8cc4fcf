"""What a :class:`~torchrl_annopref.PreferenceBuffer` accepts: its storage, the queries it is given and their ids.

Each check raises a :class:`ValueError`, :class:`KeyError` or :class:`TypeError` naming the field, what was
expected and the fix; nothing is stored until every check of a write has passed.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase, unravel_key
from torchrl.data import LazyTensorStorage, TensorStorage

from torchrl_annopref._utils import check_int
from torchrl_annopref.data.keys import PreferenceKeys
from torchrl_annopref.device import to_device

CANONICAL = PreferenceKeys()  # the names rows are kept under, in the storage and on disk
_SEGMENT_FIELDS = ("observation", "action", "explanation", "env_reward")


def validated(queries: TensorDictBase, stored_schema: dict | None, keys: PreferenceKeys) -> tuple[TensorDictBase, dict]:
    """``queries`` (named by ``keys``) checked as a whole, in the stored layout (the canonical names), and
    their schema; raises naming the field."""
    n = _checked_batch(queries)
    queries = to_device(queries, torch.device("cpu"))  # labels are stored on the CPU, whatever device they come from
    out = TensorDict({}, batch_size=[n])
    segments = [_checked_segment(queries, root, keys, n) for root in keys.segments]
    for seg, (rows, _) in zip(CANONICAL.segments, segments):
        for name, value in rows.items():
            out[seg, name] = value
    schema = _checked_pair(keys, *(found for _, found in segments))
    out["preference"] = _checked_preference(queries, keys, n)
    out["annotated"] = _checked_annotated(queries, keys, n, default=segments[0][1]["explanation"])
    _check_schema(schema, stored_schema)
    return out, schema


def _checked_batch(queries) -> int:
    """The number of queries ``N`` of a TensorDict of batch ``[N]``, ``N > 0``."""
    if not isinstance(queries, TensorDictBase):
        raise TypeError(f"queries must be a TensorDict, got {type(queries).__name__}.")
    if queries.batch_dims != 1:
        raise ValueError(f"queries must have one batch dimension [N], got batch_size {tuple(queries.batch_size)}.")
    if queries.shape[0] == 0:
        raise ValueError("queries is empty.")
    return queries.shape[0]


def _checked_segment(queries: TensorDictBase, root, keys: PreferenceKeys, n: int) -> tuple[dict, dict]:
    """One segment's stored entries (canonical leaf names) and what it holds: ``{"dims": (T, obs, act),
    "explanation": given, "env_reward": given}``."""
    given = {field: unravel_key((root, getattr(keys, field))) for field in _SEGMENT_FIELDS}
    obs, act = _get(queries, given["observation"], keys), _get(queries, given["action"], keys)
    _check_steps(given["observation"], obs, "observation")
    _check_steps(given["action"], act, "action")
    if obs.shape[1] != act.shape[1]:
        raise ValueError(f"{root}: observation has {obs.shape[1]} steps but action has {act.shape[1]}.")
    T = obs.shape[1]
    rows = {"observation": obs.to(torch.float32), "action": act.to(torch.float32)}
    explanation = queries.get(given["explanation"], None)
    rows["explanation"] = _checked_explanation(given["explanation"], explanation, n, T)
    reward = queries.get(given["env_reward"], None)
    if reward is not None:
        rows["env_reward"] = _checked_env_reward(given["env_reward"], reward, n, T)
    found = {"dims": (T, obs.shape[2], act.shape[2]), "explanation": explanation is not None}
    found["env_reward"] = reward is not None
    return rows, found


def _check_steps(key, value: torch.Tensor, name: str) -> None:
    """An observation or action entry: finite floats ``[N, T, dim]``."""
    _check_float(key, value)
    if value.ndim != 3:
        raise ValueError(f"{key} must be [N, T, {name}_dim], got shape {tuple(value.shape)}.")
    _check_finite(key, value)


def _checked_explanation(key, explanation: torch.Tensor | None, n: int, T: int) -> torch.Tensor:
    """A segment's marks: a bool mask ``[N, T]``; all-False when none was given."""
    if explanation is None:
        return torch.zeros(n, T, dtype=torch.bool)
    if explanation.dtype != torch.bool:
        raise TypeError(f"{key} must be a bool mask, got dtype {explanation.dtype}.")
    if tuple(explanation.shape) != (n, T):
        raise ValueError(
            f"{key} must be [N, T] = [{n}, {T}] (one mark per segment step), got shape {tuple(explanation.shape)}."
        )
    return explanation


def _checked_env_reward(key, reward: torch.Tensor, n: int, T: int) -> torch.Tensor:
    """A segment's true reward: finite floats ``[N, T]``, stored as float32."""
    _check_float(key, reward)
    if tuple(reward.shape) != (n, T):
        raise ValueError(f"{key} must be [N, T] = [{n}, {T}], got shape {tuple(reward.shape)}.")
    _check_finite(key, reward)
    return reward.to(torch.float32)


def _checked_pair(keys: PreferenceKeys, first: dict, second: dict) -> dict:
    """The schema of a query's two segments, which must agree in shape and in the optional entries given."""
    if first["dims"] != second["dims"]:
        raise ValueError(
            f"{keys.segment_0} and {keys.segment_1} must have the same (T, obs_dim, act_dim), got "
            f"{first['dims']} and {second['dims']}."
        )
    if first["env_reward"] != second["env_reward"]:
        raise KeyError(f"{keys.env_reward} must be given for both segments or for neither.")
    if first["explanation"] != second["explanation"]:
        raise KeyError(f"{keys.explanation} must be given for both segments or for neither.")
    T, obs_dim, act_dim = first["dims"]
    return {"segment_length": T, "observation_dim": obs_dim, "action_dim": act_dim, "env_reward": first["env_reward"]}


def _checked_preference(queries: TensorDictBase, keys: PreferenceKeys, n: int) -> torch.Tensor:
    """The labels: float32 ``[N]`` in {0, 0.5, 1}."""
    preference = _get(queries, keys.preference, keys)
    _check_float(keys.preference, preference)
    if tuple(preference.shape) != (n,):
        raise ValueError(f"{keys.preference!r} must be [N] = [{n}], got shape {tuple(preference.shape)}.")
    _check_finite(keys.preference, preference)
    allowed = (preference == 0) | (preference == 0.5) | (preference == 1)
    if not allowed.all():
        bad = preference[~allowed][:5].tolist()
        raise ValueError(f"{keys.preference!r} must be 0, 0.5 or 1 (P(segment_1 ≻ segment_0)), got {bad}.")
    return preference.to(torch.float32)


def _checked_annotated(queries: TensorDictBase, keys: PreferenceKeys, n: int, *, default: bool) -> torch.Tensor:
    """Whether each query carries explanations, bool ``[N]``; ``default`` (explanations given) when absent."""
    annotated = queries.get(keys.annotated, None)
    if annotated is None:
        return torch.full((n,), default, dtype=torch.bool)
    if annotated.dtype != torch.bool or tuple(annotated.shape) != (n,):
        raise TypeError(
            f"{keys.annotated!r} must be a bool tensor [N] = [{n}], got {annotated.dtype} {tuple(annotated.shape)}."
        )
    return annotated


def _check_schema(schema: dict, stored_schema: dict | None) -> None:
    """Later writes match the schema the first one fixed."""
    if stored_schema is not None and schema != stored_schema:
        diff = {k: (stored_schema[k], schema[k]) for k in schema if schema[k] != stored_schema[k]}
        raise ValueError(f"queries do not match the buffer's schema; (stored, given): {diff}.")


def checked_query_ids(query_ids, n: int, stored: list) -> list:
    """``n`` ids, one per query (``[None] * n`` when ``query_ids`` is None): distinct non-empty strings, none
    of them among the ``stored`` ids, since a label is stored once."""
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
    held = set(ids).intersection(stored)
    if held:
        raise ValueError(f"queries {sorted(held)[:3]} are already stored: a label is stored once.")
    return ids


def checked_storage(capacity: int | None, storage: TensorStorage | None, path: Path | None) -> TensorStorage:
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
    _check_storage_empty_on_cpu(storage, name)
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


def _check_storage_empty_on_cpu(storage: TensorStorage, name: str) -> None:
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


def _get(td: TensorDictBase, key, keys: PreferenceKeys):
    value = td.get(key, None)
    if value is None:
        hint = "" if keys == CANONICAL else f" (the buffer's keys are {keys})"
        raise KeyError(f"queries lack the required entry {key!r}{hint}.")
    return value


def _check_float(key, value: torch.Tensor) -> None:
    if not torch.is_floating_point(value):
        raise TypeError(f"{key!r} must be a floating-point tensor, got dtype {value.dtype}.")


def _check_finite(key, value: torch.Tensor) -> None:
    if not torch.isfinite(value).all():
        raise ValueError(f"{key!r} contains NaN or inf.")
