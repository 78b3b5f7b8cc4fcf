"""The run-directory exchange between a training loop and the labelling app.

The trainer *publishes* pending queries and *consumes* labelled ones; the web
app (another process, possibly started later or restarted) lists, renders and
labels them. Everything goes through one SQLite database in WAL mode,
``RUN_DIR/human/queue.sqlite``: a label is committed there before the page is
told it was saved, and it survives restarts of either side.
"""

from __future__ import annotations

import io
import json
import os
import re
import sqlite3
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_annopref.data.keys import PreferenceKeys, resolve_keys

__all__ = ["QueryQueue", "Label", "QueryConflict", "QUERY_ID_RE", "CHOICES", "parse_preference"]

_CANONICAL = PreferenceKeys()  # the names in the database, which the app reads
SEGMENTS = _CANONICAL.segments
HUMAN_DIR = "human"
DB_FILE = "queue.sqlite"
#: query ids are 32 lowercase hex digits (uuid4); anything else is refused before any lookup.
QUERY_ID_RE = re.compile(r"^[0-9a-f]{32}$")
#: the four answers; ``preference`` is P(segment_1 ≻ segment_0) as in the PreferenceBuffer.
CHOICES = {"left": 0.0, "right": 1.0, "equal": 0.5, "skip": None}
_PREF_TO_CHOICE = {0.0: "left", 1.0: "right", 0.5: "equal"}
# Keys a published query may carry, per segment (anything else is refused).
_SEGMENT_KEYS = {"observation", "action", "env_reward", "physics"}
_DROPPED = {"preference", "annotated", "explanation"}

_SCHEMA = """
CREATE TABLE IF NOT EXISTS queries (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    qid TEXT NOT NULL UNIQUE,
    created REAL NOT NULL,
    length INTEGER NOT NULL,
    render TEXT NOT NULL,
    data BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS labels (
    qid TEXT PRIMARY KEY REFERENCES queries(qid),
    choice TEXT NOT NULL CHECK (choice IN ('left', 'right', 'equal', 'skip')),
    preference REAL,
    explanation_0 TEXT NOT NULL,
    explanation_1 TEXT NOT NULL,
    annotated INTEGER NOT NULL,
    labeller TEXT NOT NULL,
    created REAL NOT NULL,
    consumed REAL
);
CREATE TABLE IF NOT EXISTS undone (
    qid TEXT NOT NULL,
    choice TEXT NOT NULL,
    explanation_0 TEXT NOT NULL,
    explanation_1 TEXT NOT NULL,
    labeller TEXT NOT NULL,
    created REAL NOT NULL,
    undone REAL NOT NULL
);
"""


class QueryConflict(Exception):
    """A label refused because of the query's state (already labelled, already consumed)."""


@dataclass(frozen=True)
class Label:
    qid: str
    choice: str
    preference: float | None
    explanation_0: list[bool]
    explanation_1: list[bool]
    annotated: bool
    labeller: str
    created: float
    consumed: float | None

    def as_json(self) -> dict:
        return {
            "query_id": self.qid,
            "choice": self.choice,
            "preference": self.preference,
            "explanation_0": self.explanation_0,
            "explanation_1": self.explanation_1,
            "annotated": self.annotated,
            "consumed": self.consumed is not None,
        }


def parse_preference(value) -> str:
    """Maps ``left/right/equal/skip`` or ``0/0.5/1`` to a choice name; ``ValueError`` otherwise."""
    if isinstance(value, str) and value in CHOICES:
        return value
    if isinstance(value, (int, float)) and not isinstance(value, bool) and float(value) in _PREF_TO_CHOICE:
        return _PREF_TO_CHOICE[float(value)]
    raise ValueError(
        f"preference must be one of 'left', 'right', 'equal', 'skip' or 0, 0.5, 1 "
        f"(P(segment_1 better than segment_0)); got {value!r}."
    )


def _mask_str(mask) -> str:
    return "".join("1" if bool(m) else "0" for m in mask)


def _mask_list(s: str) -> list[bool]:
    return [c == "1" for c in s]


def _to_blob(td: TensorDictBase) -> bytes:
    flat = {"/".join(k): v.detach().cpu().clone() for k, v in td.items(include_nested=True, leaves_only=True)}
    buf = io.BytesIO()
    torch.save(flat, buf)
    return buf.getvalue()


def _from_blob(blob: bytes) -> TensorDict:
    flat = torch.load(io.BytesIO(blob), weights_only=True)
    td = TensorDict({}, batch_size=[])
    for k, v in flat.items():
        td[tuple(k.split("/"))] = v
    return td


class QueryQueue:
    """Pending and labelled queries of one run, in ``RUN_DIR/human/queue.sqlite``.

    Safe to open from several processes and threads at once (each call opens
    its own connection; writes are serialised by SQLite).

    Args:
        run_dir: the run directory; ``RUN_DIR/human/`` is created.

    Keyword Args:
        env_name: default render spec of published queries, e.g.
            ``"walker-walk"`` (a dm_control suite ``domain-task``).
        fps: playback rate the page uses for published queries (default 20,
            about real time for DMC's 0.025 s control step at action repeat 2).
        keys: the names of the entries of the queries :meth:`publish` takes and
            :meth:`consume` returns (:class:`~torchrl_annopref.PreferenceKeys`; default
            ``PreferenceKeys()``). The database holds the canonical names whatever ``keys``
            is, since the app, another process, reads them (docs/keys.md).

    Trainer side: :meth:`publish`, :meth:`consume`, :meth:`counts`.
    App side: :meth:`next_pending`, :meth:`pending_ids`, :meth:`get`, :meth:`add_label`, :meth:`undo_last`.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        *,
        env_name: str | None = None,
        fps: float = 20.0,
        keys: PreferenceKeys | None = None,
    ):
        self.keys = resolve_keys(keys)
        self.run_dir = Path(run_dir)
        self.dir = self.run_dir / HUMAN_DIR
        self.dir.mkdir(parents=True, exist_ok=True)
        self.path = self.dir / DB_FILE
        self.env_name = env_name
        self.fps = float(fps)
        with self._connect() as conn:
            conn.execute("PRAGMA journal_mode=WAL")
            conn.executescript(_SCHEMA)

    @contextmanager
    def _connect(self, *, write: bool = False):
        conn = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
        try:
            conn.execute("PRAGMA synchronous=FULL")  # a confirmed label is on disk
            conn.execute("PRAGMA foreign_keys=ON")
            if write:
                conn.execute("BEGIN IMMEDIATE")
                try:
                    yield conn
                except BaseException:
                    conn.execute("ROLLBACK")
                    raise
                else:
                    conn.execute("COMMIT")
            else:
                yield conn
        finally:
            conn.close()

    # -- trainer side ----------------------------------------------------------------
    def publish(self, queries: TensorDictBase, *, env_name: str | None = None, fps: float | None = None) -> list[str]:
        """Stores ``queries`` (batch ``[N]``, PreferenceBuffer layout without labels) as pending.

        Per segment ``i``: ``("segment_i","observation")`` ``[N,T,obs]`` and
        ``("segment_i","action")`` ``[N,T,act]`` are required;
        ``("segment_i","env_reward")`` ``[N,T]`` is kept for analysis (never shown);
        ``("segment_i","physics")`` ``[N,T,P]`` (DMC: ``physics.get_state()`` per
        step) is what the renderer replays. ``preference``, ``annotated`` and
        ``explanation`` entries, if present, are dropped. Returns the query ids.
        """
        if not isinstance(queries, TensorDictBase) or queries.batch_dims != 1 or queries.shape[0] == 0:
            raise ValueError("queries must be a non-empty TensorDict with batch [N].")
        if self.keys != _CANONICAL:  # named as given here: the checks below name the canonical entries
            self.keys.check(queries, [k for f in ("observation", "action") for k in self.keys.segment_entries(f)],
                            "QueryQueue.publish")
            queries = self.keys.rename(queries, _CANONICAL)
        n = queries.shape[0]
        T = None
        for seg in SEGMENTS:
            if seg not in queries.keys():
                raise KeyError(f"queries lack {seg!r}.")
            extra = set(queries[seg].keys()) - _SEGMENT_KEYS - _DROPPED
            if extra:
                raise KeyError(f"unknown entries under {seg!r}: {sorted(extra)}; allowed: {sorted(_SEGMENT_KEYS)}.")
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
        top_extra = set(queries.keys()) - set(SEGMENTS) - _DROPPED
        if top_extra:
            raise KeyError(f"unknown top-level entries {sorted(top_extra)}.")
        keep = queries.select(*[(s, k) for s in SEGMENTS for k in _SEGMENT_KEYS], strict=False)
        render = json.dumps({"env_name": env_name or self.env_name, "fps": float(fps or self.fps)})
        now = time.time()
        qids = [uuid.uuid4().hex for _ in range(n)]
        with self._connect(write=True) as conn:
            conn.executemany(
                "INSERT INTO queries (qid, created, length, render, data) VALUES (?, ?, ?, ?, ?)",
                [(qid, now, T, render, _to_blob(keep[i])) for i, qid in enumerate(qids)],
            )
        return qids

    def consume(self, max_labels: int | None = None, *, buffer=None, query_ids=None) -> TensorDict:
        """Returns the labels not consumed yet, each exactly once, as a TensorDict ``[n]``.

        The result is in the PreferenceBuffer layout (observation, action,
        explanation, optional env_reward, ``annotated``, ``preference``, named by
        ``keys``) and may have ``n == 0``. Skipped queries are never returned. ``query_ids``
        restricts to those ids.

        With ``buffer`` (a :class:`~torchrl_annopref.PreferenceBuffer`, ideally
        with ``path=``) the labels are stored in it with their query ids
        *before* they are marked consumed, inside one SQLite transaction, so
        each label is stored exactly once: if ``extend`` fails nothing is
        consumed, and labels the buffer already holds (a process killed after
        the buffer's save and before this commit) are marked consumed without
        being stored or returned again.
        """
        with self._connect(write=True) as conn:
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
            if query_ids is not None:
                wanted = set(query_ids)
                rows = [r for r in rows if r[0] in wanted]
            if max_labels is not None:
                rows = rows[:max_labels]
            out = _CANONICAL.rename(self._labelled_td(rows), self.keys)
            if buffer is not None and rows:
                buffer.extend(out, query_ids=[r[0] for r in rows])  # durable before the commit below
            now = time.time()
            conn.executemany("UPDATE labels SET consumed = ? WHERE qid = ?", [(now, r[0]) for r in held + rows])
        return out

    @staticmethod
    def _labelled_td(rows) -> TensorDict:
        tds = []
        for _qid, pref, e0, e1, annotated, blob in rows:
            td = _from_blob(blob)
            for seg, mask in zip(SEGMENTS, (e0, e1)):
                td[seg, "explanation"] = torch.tensor(_mask_list(mask), dtype=torch.bool)
                if (seg, "physics") in td.keys(include_nested=True):
                    del td[seg, "physics"]
            td["annotated"] = torch.tensor(bool(annotated))
            td["preference"] = torch.tensor(float(pref), dtype=torch.float32)
            tds.append(td)
        if not tds:
            return TensorDict({}, batch_size=[0])
        return torch.stack(tds, 0).to_tensordict()  # type: ignore[attr-defined]  # a stack of TensorDicts

    def counts(self) -> dict:
        """``{"total", "pending", "labelled", "skipped", "consumed"}`` over all published queries."""
        with self._connect() as conn:
            total = conn.execute("SELECT COUNT(*) FROM queries").fetchone()[0]
            rows = dict(conn.execute("SELECT choice = 'skip', COUNT(*) FROM labels GROUP BY choice = 'skip'").fetchall())
            consumed = conn.execute("SELECT COUNT(*) FROM labels WHERE consumed IS NOT NULL").fetchone()[0]
        labelled, skipped = rows.get(0, 0), rows.get(1, 0)
        return {
            "total": total,
            "pending": total - labelled - skipped,
            "labelled": labelled,
            "skipped": skipped,
            "consumed": consumed,
        }

    def status_of(self, query_ids) -> dict[str, str]:
        """``{qid: "pending" | "labelled" | "skipped" | "consumed" | "unknown"}``."""
        query_ids = list(query_ids)
        out = dict.fromkeys(query_ids, "unknown")
        with self._connect() as conn:
            for (qid,) in conn.execute("SELECT qid FROM queries"):
                if qid in out:
                    out[qid] = "pending"
            for qid, choice, consumed in conn.execute("SELECT qid, choice, consumed FROM labels"):
                if qid in out:
                    out[qid] = "skipped" if choice == "skip" else ("consumed" if consumed else "labelled")
        return out

    # -- app side --------------------------------------------------------------------
    _PENDING = "FROM queries q LEFT JOIN labels l ON l.qid = q.qid WHERE l.qid IS NULL"  # unlabelled queries

    def pending_ids(self, limit: int | None = None) -> list[str]:
        """Unlabelled queries, oldest first (the ``limit`` oldest when given)."""
        with self._connect() as conn:
            rows = conn.execute(f"SELECT q.qid {self._PENDING} ORDER BY q.seq LIMIT ?",
                                (-1 if limit is None else limit,)).fetchall()  # LIMIT -1: no limit
        return [r[0] for r in rows]

    def next_pending(self, after: str | None = None) -> str | None:
        """The oldest unlabelled query, or None; with ``after`` (a pending query's id) the next
        pending one published after it, wrapping round to the oldest: a labeller can pass a
        query by without answering it. An ``after`` that is not pending is ignored.

        Examples:
            >>> import tempfile, torch
            >>> from tensordict import TensorDict
            >>> from torchrl_annopref.human import QueryQueue
            >>> seg = {"observation": torch.zeros(3, 5, 4), "action": torch.zeros(3, 5, 2)}  # [N, T, dim]
            >>> queue = QueryQueue(tempfile.mkdtemp(), env_name="walker-walk")
            >>> a, b, c = queue.publish(TensorDict({"segment_0": seg, "segment_1": seg}, batch_size=[3]))
            >>> queue.next_pending() == a, queue.next_pending(after=a) == b, queue.next_pending(after=c) == a
            (True, True, True)
            >>> _ = queue.add_label(b, "left")
            >>> queue.next_pending(after=a) == c, queue.pending_ids(limit=1) == [a]
            (True, True)
        """
        with self._connect() as conn:
            seq = conn.execute(f"SELECT q.seq {self._PENDING} AND q.qid = ?", (after,)).fetchone() \
                if after is not None else None
            row = None
            if seq is not None:
                row = conn.execute(f"SELECT q.qid {self._PENDING} AND q.seq > ? ORDER BY q.seq LIMIT 1",
                                   seq).fetchone()
            if row is None:
                row = conn.execute(f"SELECT q.qid {self._PENDING} ORDER BY q.seq LIMIT 1").fetchone()
        return None if row is None else row[0]

    def get(self, qid: str) -> dict | None:
        """``{"qid", "index", "length", "render", "data", "label"}`` of one query, or None if unknown."""
        if not isinstance(qid, str) or not QUERY_ID_RE.match(qid):
            return None
        with self._connect() as conn:
            row = conn.execute("SELECT seq, length, render, data FROM queries WHERE qid = ?", (qid,)).fetchone()
            if row is None:
                return None
            index = conn.execute("SELECT COUNT(*) FROM queries WHERE seq <= ?", (row[0],)).fetchone()[0]
        return {
            "qid": qid,
            "index": index,
            "length": row[1],
            "render": json.loads(row[2]),
            "data": _from_blob(row[3]),
            "label": self.label(qid),
        }

    def label(self, qid: str) -> Label | None:
        with self._connect() as conn:
            row = conn.execute(
                "SELECT qid, choice, preference, explanation_0, explanation_1, annotated, labeller, created, consumed "
                "FROM labels WHERE qid = ?",
                (qid,),
            ).fetchone()
        return None if row is None else _label(row)

    def add_label(
        self,
        qid: str,
        preference,
        explanation_0=None,
        explanation_1=None,
        *,
        annotated: bool | None = None,
        labeller: str = "",
    ) -> Label:
        """Stores one answer durably (committed on return).

        ``preference``: ``left`` (segment_0 better, 0.0), ``right`` (1.0),
        ``equal`` (0.5), ``skip``, or the numbers. Masks: ``T`` booleans each,
        all-False when omitted. ``annotated`` is True when any step is marked,
        or when the caller passes ``annotated=True`` ("I checked; no step
        stands out"); ``annotated=False`` with marks is refused. Raises
        ``KeyError`` (unknown query), ``ValueError`` (malformed answer),
        :class:`QueryConflict` (the query already has a label).
        """
        choice = parse_preference(preference)
        if not isinstance(qid, str) or not QUERY_ID_RE.match(qid):
            raise KeyError(f"unknown query id {qid!r}.")
        with self._connect(write=True) as conn:
            row = conn.execute("SELECT length FROM queries WHERE qid = ?", (qid,)).fetchone()
            if row is None:
                raise KeyError(f"unknown query id {qid!r}.")
            T = row[0]
            masks = []
            for name, mask in (("explanation_0", explanation_0), ("explanation_1", explanation_1)):
                mask = [False] * T if mask is None else [bool(m) for m in mask]
                if len(mask) != T:
                    raise ValueError(f"{name} must have one entry per step (T={T}), got {len(mask)}.")
                masks.append(mask)
            marked = any(masks[0]) or any(masks[1])
            if choice == "skip":
                masks, marked, annotated = [[False] * T, [False] * T], False, False
            elif annotated is False and marked:
                raise ValueError("annotated=False contradicts the marked steps; omit it or clear the marks.")
            is_annotated = bool(marked or annotated)
            existing = conn.execute("SELECT choice FROM labels WHERE qid = ?", (qid,)).fetchone()
            if existing is not None:
                raise QueryConflict(f"query {qid} is already answered ({existing[0]}); undo it first to change it.")
            now = time.time()
            conn.execute(
                "INSERT INTO labels (qid, choice, preference, explanation_0, explanation_1, annotated, labeller, created)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (qid, choice, CHOICES[choice], _mask_str(masks[0]), _mask_str(masks[1]), int(is_annotated), labeller, now),
            )
        return Label(qid, choice, CHOICES[choice], masks[0], masks[1], is_annotated, labeller, now, None)

    def undo_last(self, labeller: str) -> Label:
        """Withdraws ``labeller``'s most recent answer, if the trainer has not consumed it.

        Only the very last answer of that labeller is considered (no walking
        back past a consumed one). The withdrawn answer is kept in the
        ``undone`` table for the record and the query becomes pending again.
        Raises ``LookupError`` when there is nothing to undo and
        :class:`QueryConflict` when the last answer was already consumed.
        """
        with self._connect(write=True) as conn:
            row = conn.execute(
                "SELECT qid, choice, preference, explanation_0, explanation_1, annotated, labeller, created, consumed "
                "FROM labels WHERE labeller = ? ORDER BY created DESC, rowid DESC LIMIT 1",
                (labeller,),
            ).fetchone()
            if row is None:
                raise LookupError("nothing to undo for this labeller.")
            label = _label(row)
            if label.consumed is not None:
                raise QueryConflict(f"the last answer (query {label.qid}) was already consumed by the trainer.")
            conn.execute(
                "INSERT INTO undone (qid, choice, explanation_0, explanation_1, labeller, created, undone)"
                " VALUES (?, ?, ?, ?, ?, ?, ?)",
                (label.qid, label.choice, row[3], row[4], labeller, label.created, time.time()),
            )
            conn.execute("DELETE FROM labels WHERE qid = ?", (label.qid,))
        return label


def _label(row) -> Label:
    qid, choice, pref, e0, e1, annotated, labeller, created, consumed = row
    return Label(qid, choice, pref, _mask_list(e0), _mask_list(e1), bool(annotated), labeller, created, consumed)
