"""Consuming labels: each stored answer handed to the trainer (and its label store) exactly once."""

from __future__ import annotations

import time

import torch
from tensordict import TensorDict

from torchrl_annopref.data.keys import PreferenceKeys
from torchrl_annopref.human._queue_db import from_blob, mask_list, write_room
from torchrl_annopref.human._queue_publish import CANONICAL, SEGMENTS


def consume_in(conn, keys: PreferenceKeys, max_labels: int | None, buffer, query_ids) -> TensorDict:
    """The labels not consumed yet (at most ``max_labels``, only ``query_ids`` when given), named by ``keys``,
    marked consumed in ``conn``'s transaction; with ``buffer``, stored in it first, up to its room."""
    sql = (
        "SELECT l.qid, l.preference, l.explanation_0, l.explanation_1, l.annotated, q.data "
        "FROM labels l JOIN queries q ON q.qid = l.qid "
        "WHERE l.consumed IS NULL AND l.choice != 'skip' ORDER BY q.seq"
    )
    rows = conn.execute(sql).fetchall()
    held = []  # already in the buffer: stored by a consume whose commit never happened
    if buffer is not None:
        in_buffer = set(buffer.query_ids)
        held = [r for r in rows if r[0] in in_buffer]
        rows = [r for r in rows if r[0] not in in_buffer]
        room = buffer.capacity - len(buffer)  # what does not fit stays unconsumed, for a later call
        max_labels = room if max_labels is None else min(max_labels, room)
    if query_ids is not None:
        wanted = set(query_ids)
        rows = [r for r in rows if r[0] in wanted]
    if max_labels is not None:
        rows = rows[:max_labels]
    out = CANONICAL.rename(_labelled(rows), keys)
    if buffer is not None and rows:
        buffer.extend(out, query_ids=[r[0] for r in rows])  # durable before the commit below
    now = time.time()
    conn.executemany("UPDATE labels SET consumed = ? WHERE qid = ?", [(now, r[0]) for r in held + rows])
    if buffer is not None:
        write_room(conn, buffer.capacity - len(buffer))
    return out


def _labelled(rows) -> TensorDict:
    """The labelled queries of ``rows`` in the PreferenceBuffer layout (canonical names), without physics."""
    tds = []
    for _qid, pref, e0, e1, annotated, blob in rows:
        td = from_blob(blob)
        for seg, mask in zip(SEGMENTS, (e0, e1)):
            td[seg, "explanation"] = torch.tensor(mask_list(mask), dtype=torch.bool)
            if (seg, "physics") in td.keys(include_nested=True):
                del td[seg, "physics"]
        td["annotated"] = torch.tensor(bool(annotated))
        td["preference"] = torch.tensor(float(pref), dtype=torch.float32)
        tds.append(td)
    if not tds:
        return TensorDict({}, batch_size=[0])
    return torch.stack(tds, 0).to_tensordict()  # type: ignore[attr-defined]  # a stack of TensorDicts
