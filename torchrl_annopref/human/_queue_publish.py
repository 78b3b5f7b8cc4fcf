"""Publishing queries: what a pending query may hold, and storing a round of them once."""

from __future__ import annotations

import json
import time
import uuid

import torch
from tensordict import TensorDictBase

from torchrl_annopref.data.keys import PreferenceKeys
from torchrl_annopref.human._queue_db import mask_str, to_blob

CANONICAL = PreferenceKeys()  # the names in the database, which the app reads
SEGMENTS = CANONICAL.segments
PROPOSAL = "proposal"  # ("segment_i", "proposal") [N, T] bool: the steps the reward model proposes to mark
# Keys a published query may carry, per segment (anything else is refused).
_SEGMENT_KEYS = {"observation", "action", "env_reward", "physics"}
_DROPPED = {"preference", "annotated", "explanation"}


def checked_pending(queries: TensorDictBase, keys: PreferenceKeys) -> tuple[TensorDictBase, int, list]:
    """``queries`` under the canonical names, their number of steps ``T`` and each query's proposals as
    stored (``[None, None]`` without); raises naming the entry that is missing, unknown or misshapen."""
    if not isinstance(queries, TensorDictBase) or queries.batch_dims != 1 or queries.shape[0] == 0:
        raise ValueError("queries must be a non-empty TensorDict with batch [N].")
    if keys != CANONICAL:  # named as given here: the checks below name the canonical entries
        keys.check(
            queries, [k for f in ("observation", "action") for k in keys.segment_entries(f)], "QueryQueue.publish"
        )
        queries = keys.rename(queries, CANONICAL)
    T = None
    for seg in SEGMENTS:
        T = _checked_segment(queries, seg, T)
    assert T is not None  # set by the first segment's observation
    proposals = _checked_proposals(queries, T)
    top_extra = set(queries.keys()) - set(SEGMENTS) - _DROPPED
    if top_extra:
        raise KeyError(f"unknown top-level entries {sorted(top_extra)}.")
    return queries, T, proposals


def _checked_segment(queries: TensorDictBase, seg: str, T: int | None) -> int:
    """Checks segment ``seg``'s entries; returns the number of steps (``T``, when given, is the other's)."""
    if seg not in queries.keys():
        raise KeyError(f"queries lack {seg!r}.")
    extra = set(queries[seg].keys()) - _SEGMENT_KEYS - _DROPPED - {PROPOSAL}
    if extra:
        raise KeyError(
            f"unknown entries under {seg!r}: {sorted(extra)}; allowed: {sorted(_SEGMENT_KEYS | {PROPOSAL})}."
        )
    for key in ("observation", "action"):
        value = queries.get((seg, key), None)
        if value is None:
            raise KeyError(f"queries lack the required entry {(seg, key)!r}.")
        if value.ndim != 3:
            raise ValueError(f"{(seg, key)} must be [N, T, dim], got {tuple(value.shape)}.")
        if T is None:
            T = value.shape[1]
        elif value.shape[1] != T:
            raise ValueError(f"{(seg, key)} has {value.shape[1]} steps, expected {T}.")
    for key, ndim in (("env_reward", 2), ("physics", 3)):
        value = queries.get((seg, key), None)
        if value is not None and (value.ndim != ndim or value.shape[1] != T):
            raise ValueError(f"{(seg, key)} must have {ndim} dims with T={T} steps, got {tuple(value.shape)}.")
    assert T is not None
    return T


def _checked_proposals(queries: TensorDictBase, T: int) -> list:
    """Each query's proposed marks as stored, ``[segment_0's, segment_1's]`` (``[None, None]`` without)."""
    n = queries.shape[0]
    proposals = [queries.get((seg, PROPOSAL), None) for seg in SEGMENTS]
    if (proposals[0] is None) != (proposals[1] is None):
        raise KeyError(
            f"queries have {(SEGMENTS[proposals[0] is None], PROPOSAL)!r} but not "
            f"{(SEGMENTS[proposals[0] is not None], PROPOSAL)!r}: propose for both segments or neither."
        )
    for seg, value in zip(SEGMENTS, proposals):
        if value is not None and (value.dtype != torch.bool or tuple(value.shape) != (n, T)):
            raise ValueError(
                f"{(seg, PROPOSAL)} must be bool [N, T] = [{n}, {T}], got {value.dtype} {tuple(value.shape)}."
            )
    return [[None, None] if proposals[0] is None else [mask_str(p[i]) for p in proposals] for i in range(n)]


def pending_rows(queries: TensorDictBase, T: int, proposals: list, render: dict, round_index: int | None) -> list:
    """The ``queries`` table's rows of checked ``queries``, each with a new id (its first column)."""
    keep = queries.select(*[(s, k) for s in SEGMENTS for k in _SEGMENT_KEYS], strict=False)
    rendered, now = json.dumps(render), time.time()
    return [
        (uuid.uuid4().hex, now, T, rendered, to_blob(keep[i]), round_index, *proposals[i])
        for i in range(queries.shape[0])
    ]


def insert_round(conn, rows: list, round_index: int | None) -> list[str]:
    """Stores ``rows`` as pending in ``conn``'s transaction and reopens a finished run; returns their ids.

    A round already published is published once: its ids are returned and nothing is stored."""
    if round_index is not None:
        published = [r[0] for r in conn.execute("SELECT qid FROM queries WHERE round = ? ORDER BY seq", (round_index,))]
        if published:
            if len(published) != len(rows):
                raise ValueError(
                    f"round {round_index} was published with {len(published)} queries, "
                    f"now with {len(rows)}: is this the run that published it?"
                )
            return published
    conn.executemany(
        "INSERT INTO queries (qid, created, length, render, data, round, proposal_0, proposal_1)"
        " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
        rows,
    )
    conn.execute("DELETE FROM run WHERE key = 'finished'")
    return [row[0] for row in rows]
