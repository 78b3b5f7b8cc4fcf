"""The run-directory exchange between a training loop and the labelling app.

The trainer *publishes* pending queries and *consumes* labelled ones; the web
app (another process, possibly started later or restarted) lists, renders and
labels them. Everything goes through one SQLite database in WAL mode,
``RUN_DIR/human/queue.sqlite``: a label is committed there before the page is
told it was saved, and it survives restarts of either side.
"""

from __future__ import annotations

import dataclasses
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

from torchrl_annopref._utils import check_int
from torchrl_annopref.data.keys import PreferenceKeys, resolve_keys

__all__ = ["QueryQueue", "Label", "QueryConflict", "QueryClosed", "QUERY_ID_RE", "CHOICES", "parse_preference"]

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
PROPOSAL = "proposal"  # ("segment_i", "proposal") [N, T] bool: the steps the reward model proposes to mark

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
CREATE TABLE IF NOT EXISTS shown (
    qid TEXT NOT NULL,
    labeller TEXT NOT NULL,
    first REAL NOT NULL,
    PRIMARY KEY (qid, labeller)
);
CREATE TABLE IF NOT EXISTS run (
    key TEXT PRIMARY KEY,
    value REAL NOT NULL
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


# Columns added since the first schema, with their definitions: an older database gets them on open.
_ADDED_COLUMNS = {
    "queries": {"round": "INTEGER", "withdrawn": "REAL", "proposal_0": "TEXT", "proposal_1": "TEXT"},
    # The cost of an answer (label_costs); NULL in labels given before they were recorded.
    "labels": {
        "shown": "REAL",
        "toggles": "INTEGER",
        "proposals_shown": "INTEGER",
        "proposals_kept": "INTEGER",
        "proposals_removed": "INTEGER",
        "marks_added": "INTEGER",
    },
}


class QueryConflict(Exception):
    """A label refused because of the query's state (already labelled, already consumed)."""


class QueryClosed(QueryConflict):
    """A label refused before anything is stored because the run wants no more: the query was withdrawn
    (the run finished) or the trainer's label store has no room for another label."""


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
    repeated: bool = False  # add_label: the same answer was already stored (a retried request)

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
        self._migrate()

    def _migrate(self) -> None:
        """Adds the columns an older database lacks (NULL in its rows: no round, not withdrawn); nothing is lost."""

        def missing(conn):
            return [
                (table, name, kind)
                for table, columns in _ADDED_COLUMNS.items()
                for name, kind in columns.items()
                if name not in {row[1] for row in conn.execute(f"PRAGMA table_info({table})")}
            ]

        with self._connect() as conn:
            if not missing(conn):
                return
        with self._connect(write=True) as conn:  # looked at again: another process may have migrated meanwhile
            for table, name, kind in missing(conn):
                conn.execute(f"ALTER TABLE {table} ADD COLUMN {name} {kind}")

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
    def publish(
        self,
        queries: TensorDictBase,
        *,
        env_name: str | None = None,
        fps: float | None = None,
        round_index: int | None = None,
    ) -> list[str]:
        """Stores ``queries`` (batch ``[N]``, PreferenceBuffer layout without labels) as pending.

        Per segment ``i``: ``("segment_i","observation")`` ``[N,T,obs]`` and
        ``("segment_i","action")`` ``[N,T,act]`` are required;
        ``("segment_i","env_reward")`` ``[N,T]`` is kept for analysis (never shown);
        ``("segment_i","physics")`` ``[N,T,P]`` (DMC: ``physics.get_state()`` per
        step) is what the renderer replays. ``("segment_i","proposal")`` ``[N,T]`` bool, for
        both segments or neither, are the steps the reward model proposes to mark
        (:func:`~torchrl_annopref.propose_marks`): the page shows them pre-marked and the
        queue keeps them beside the person's final marks. ``preference``, ``annotated`` and
        ``explanation`` entries, if present, are dropped. Returns the query ids.

        With ``round_index`` the publication is the trainer's round of that number, and
        publishing a round is done once: when the queue already holds that round's queries
        (a trainer killed after publishing them, resumed from a checkpoint taken before the
        round), their ids are returned and nothing new is stored, so the people's answers
        to them, given before or during the downtime, are the round's answers and no query
        is asked twice. The round's size must then be the one published (else ValueError).
        Publishing reopens a finished run (:meth:`finish`) to new answers.
        """
        if not isinstance(queries, TensorDictBase) or queries.batch_dims != 1 or queries.shape[0] == 0:
            raise ValueError("queries must be a non-empty TensorDict with batch [N].")
        if self.keys != _CANONICAL:  # named as given here: the checks below name the canonical entries
            self.keys.check(
                queries,
                [k for f in ("observation", "action") for k in self.keys.segment_entries(f)],
                "QueryQueue.publish",
            )
            queries = self.keys.rename(queries, _CANONICAL)
        n = queries.shape[0]
        T = None
        for seg in SEGMENTS:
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
        proposal_strs = [
            [None, None] if proposals[0] is None else [_mask_str(p[i]) for p in proposals] for i in range(n)
        ]
        top_extra = set(queries.keys()) - set(SEGMENTS) - _DROPPED
        if top_extra:
            raise KeyError(f"unknown top-level entries {sorted(top_extra)}.")
        keep = queries.select(*[(s, k) for s in SEGMENTS for k in _SEGMENT_KEYS], strict=False)
        render = json.dumps({"env_name": env_name or self.env_name, "fps": float(fps or self.fps)})
        if round_index is not None:
            check_int("round_index", round_index, low=0)
        now = time.time()
        qids = [uuid.uuid4().hex for _ in range(n)]
        blobs = [_to_blob(keep[i]) for i in range(n)]  # outside the transaction: it holds the write lock
        with self._connect(write=True) as conn:
            if round_index is not None:
                published = [
                    r[0] for r in conn.execute("SELECT qid FROM queries WHERE round = ? ORDER BY seq", (round_index,))
                ]
                if published:
                    if len(published) != n:
                        raise ValueError(
                            f"round {round_index} was published with {len(published)} queries, "
                            f"now with {n}: is this the run that published it?"
                        )
                    return published
            conn.executemany(
                "INSERT INTO queries (qid, created, length, render, data, round, proposal_0, proposal_1)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                [
                    (qid, now, T, render, blob, round_index, *props)
                    for qid, blob, props in zip(qids, blobs, proposal_strs)
                ],
            )
            conn.execute("DELETE FROM run WHERE key = 'finished'")
        return qids

    def round_ids(self, round_index: int) -> list[str]:
        """The ids of the queries published as round ``round_index`` (oldest first; empty if none)."""
        with self._connect() as conn:
            return [r[0] for r in conn.execute("SELECT qid FROM queries WHERE round = ? ORDER BY seq", (round_index,))]

    def set_room(self, room: int | None) -> None:
        """How many more labels the trainer can store (``None``: no limit). The app refuses an answer
        that would leave more unconsumed labels than that, before storing it (:meth:`add_label`)."""
        with self._connect(write=True) as conn:
            _write_room(conn, room)

    def run_state(self) -> dict:
        """``{"finished": bool, "room": int | None}``: whether the trainer wants no more answers
        (:meth:`finish`) and how many more labels it can store."""
        with self._connect() as conn:
            state = dict(conn.execute("SELECT key, value FROM run").fetchall())
        room = state.get("room")
        return {"finished": "finished" in state, "room": None if room is None else int(room)}

    def finish(self, *, buffer=None) -> TensorDict:
        """The trainer wants no more answers: in one transaction, the labels not consumed yet are
        consumed (into ``buffer`` when given, up to its room, as :meth:`consume`), every query
        still unanswered is withdrawn (the app offers it no more, and refuses an answer to it
        before storing anything: :class:`QueryClosed`), and the run is marked finished.

        An answer is either committed before this transaction, and then consumed by it, or
        refused after it: none is acknowledged to a person and then dropped. Returns the
        labels consumed (``[n]``).
        """
        with self._connect(write=True) as conn:
            out = self._consume_in(conn, None, buffer, None)
            now = time.time()
            conn.execute(
                "UPDATE queries SET withdrawn = ? WHERE withdrawn IS NULL AND qid NOT IN (SELECT qid FROM labels)",
                (now,),
            )
            conn.execute("INSERT OR REPLACE INTO run (key, value) VALUES ('finished', ?)", (now,))
        return out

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
        being stored or returned again. At most the buffer's room (``capacity - len(buffer)``)
        is taken; the rest stays unconsumed for a later call, and the room left is written for
        the app (:meth:`set_room`).
        """
        with self._connect(write=True) as conn:
            return self._consume_in(conn, max_labels, buffer, query_ids)

    def _consume_in(self, conn, max_labels, buffer, query_ids) -> TensorDict:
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
        out = _CANONICAL.rename(self._labelled_td(rows), self.keys)
        if buffer is not None and rows:
            buffer.extend(out, query_ids=[r[0] for r in rows])  # durable before the commit below
        now = time.time()
        conn.executemany("UPDATE labels SET consumed = ? WHERE qid = ?", [(now, r[0]) for r in held + rows])
        if buffer is not None:
            _write_room(conn, buffer.capacity - len(buffer))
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
        """``{"total", "pending", "labelled", "skipped", "consumed", "withdrawn"}`` over all published
        queries; ``withdrawn``: unanswered when the run finished (:meth:`finish`), not pending."""
        with self._connect() as conn:
            total = conn.execute("SELECT COUNT(*) FROM queries").fetchone()[0]
            rows = dict(
                conn.execute("SELECT choice = 'skip', COUNT(*) FROM labels GROUP BY choice = 'skip'").fetchall()
            )
            consumed = conn.execute("SELECT COUNT(*) FROM labels WHERE consumed IS NOT NULL").fetchone()[0]
            withdrawn = conn.execute(f"SELECT COUNT(*) {self._UNANSWERED} AND q.withdrawn IS NOT NULL").fetchone()[0]
        labelled, skipped = rows.get(0, 0), rows.get(1, 0)
        return {
            "total": total,
            "pending": total - labelled - skipped - withdrawn,
            "labelled": labelled,
            "skipped": skipped,
            "consumed": consumed,
            "withdrawn": withdrawn,
        }

    def status_of(self, query_ids) -> dict[str, str]:
        """``{qid: "pending" | "labelled" | "skipped" | "consumed" | "withdrawn" | "unknown"}``."""
        query_ids = list(query_ids)
        out = dict.fromkeys(query_ids, "unknown")
        with self._connect() as conn:
            for qid, withdrawn in conn.execute("SELECT qid, withdrawn FROM queries"):
                if qid in out:
                    out[qid] = "pending" if withdrawn is None else "withdrawn"
            for qid, choice, consumed in conn.execute("SELECT qid, choice, consumed FROM labels"):
                if qid in out:
                    out[qid] = "skipped" if choice == "skip" else ("consumed" if consumed else "labelled")
        return out

    # -- app side --------------------------------------------------------------------
    _UNANSWERED = "FROM queries q LEFT JOIN labels l ON l.qid = q.qid WHERE l.qid IS NULL"
    _PENDING = _UNANSWERED + " AND q.withdrawn IS NULL"  # unanswered queries the run still wants

    def pending_ids(self, limit: int | None = None) -> list[str]:
        """Unanswered queries the run still wants, oldest first (the ``limit`` oldest when given)."""
        with self._connect() as conn:
            rows = conn.execute(
                f"SELECT q.qid {self._PENDING} ORDER BY q.seq LIMIT ?", (-1 if limit is None else limit,)
            ).fetchall()  # LIMIT -1: no limit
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
            seq = (
                conn.execute(f"SELECT q.seq {self._PENDING} AND q.qid = ?", (after,)).fetchone()
                if after is not None
                else None
            )
            row = None
            if seq is not None:
                row = conn.execute(f"SELECT q.qid {self._PENDING} AND q.seq > ? ORDER BY q.seq LIMIT 1", seq).fetchone()
            if row is None:
                row = conn.execute(f"SELECT q.qid {self._PENDING} ORDER BY q.seq LIMIT 1").fetchone()
        return None if row is None else row[0]

    def get(self, qid: str) -> dict | None:
        """``{"qid", "index", "length", "render", "data", "label"}`` of one query, or None if unknown."""
        if not isinstance(qid, str) or not QUERY_ID_RE.match(qid):
            return None
        with self._connect() as conn:
            row = conn.execute(
                "SELECT seq, length, render, data, proposal_0, proposal_1 FROM queries WHERE qid = ?", (qid,)
            ).fetchone()
            if row is None:
                return None
            index = conn.execute("SELECT COUNT(*) FROM queries WHERE seq <= ?", (row[0],)).fetchone()[0]
        return {
            "qid": qid,
            "index": index,
            "length": row[1],
            "render": json.loads(row[2]),
            "data": _from_blob(row[3]),
            "proposals": None if row[4] is None else [_mask_list(row[4]), _mask_list(row[5])],
            "label": self.label(qid),
        }

    def mark_shown(self, qid: str, labeller: str) -> None:
        """Records when ``qid`` was first shown to ``labeller`` (later calls change nothing): the start
        of the answer's time in :meth:`label_costs`."""
        with self._connect(write=True) as conn:
            conn.execute(
                "INSERT OR IGNORE INTO shown (qid, labeller, first) VALUES (?, ?, ?)", (qid, labeller, time.time())
            )

    def label_costs(self) -> list[dict]:
        """What each answer cost its labeller, oldest answer first: one dict per stored answer with
        ``qid, round, labeller, choice, shown, answered, seconds`` (from first shown to answered;
        None if it was never recorded as shown), ``marks`` (steps marked in both segments),
        ``toggles`` (mark flips the page counted), ``proposals_shown`` and, against the model's
        proposals, ``proposed, proposals_kept, proposals_removed, marks_added`` (None for answers
        recorded before costs were)."""
        sql = (
            "SELECT l.qid, q.round, l.labeller, l.choice, l.shown, l.created, l.explanation_0, l.explanation_1, "
            "l.toggles, l.proposals_shown, q.proposal_0, q.proposal_1, l.proposals_kept, l.proposals_removed, "
            "l.marks_added FROM labels l JOIN queries q ON q.qid = l.qid ORDER BY l.created, l.rowid"
        )
        with self._connect() as conn:
            rows = conn.execute(sql).fetchall()
        out = []
        for qid, rnd, labeller, choice, shown, answered, e0, e1, toggles, p_shown, p0, p1, kept, removed, added in rows:
            out.append(
                {
                    "qid": qid,
                    "round": rnd,
                    "labeller": labeller,
                    "choice": choice,
                    "shown": shown,
                    "answered": answered,
                    "seconds": None if shown is None else answered - shown,
                    "marks": (e0 + e1).count("1"),
                    "toggles": toggles,
                    "proposals_shown": None if p_shown is None else bool(p_shown),
                    "proposed": None if p0 is None else (p0 + p1).count("1"),
                    "proposals_kept": kept,
                    "proposals_removed": removed,
                    "marks_added": added,
                }
            )
        return out

    def label(self, qid: str) -> Label | None:
        with self._connect() as conn:
            row = conn.execute(f"SELECT {_LABEL_COLUMNS} FROM labels WHERE qid = ?", (qid,)).fetchone()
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
        toggles: int | None = None,
        proposals_shown: bool | None = None,
    ) -> Label:
        """Stores one answer durably (committed on return).

        ``preference``: ``left`` (segment_0 better, 0.0), ``right`` (1.0),
        ``equal`` (0.5), ``skip``, or the numbers. Masks: ``T`` booleans each,
        all-False when omitted. ``annotated`` is True when any step is marked,
        or when the caller passes ``annotated=True`` ("I checked; no step
        stands out"); ``annotated=False`` with marks is refused. Raises
        ``KeyError`` (unknown query), ``ValueError`` (malformed answer),
        :class:`QueryConflict` (the query already has another answer), :class:`QueryClosed` (the
        run wants no more: the query was withdrawn, or the trainer's store has no room), each
        before anything is stored. The very answer already stored (a retry whose first reply
        was lost) is no conflict: the stored label is returned with ``repeated=True``.

        The answer's cost is stored beside it (:meth:`label_costs`): ``toggles``, the mark flips
        the page counted (an int >= 0, or None), whether the model's proposals were shown
        (``proposals_shown``; default: whether the query has proposals), when the query was first
        shown to ``labeller`` (:meth:`mark_shown`), and, against the proposals shown, how many
        were kept and removed and how many marks were added.
        """
        if toggles is not None:
            check_int("toggles", toggles, low=0)
        choice = parse_preference(preference)
        if not isinstance(qid, str) or not QUERY_ID_RE.match(qid):
            raise KeyError(f"unknown query id {qid!r}.")
        with self._connect(write=True) as conn:
            row = conn.execute(
                "SELECT length, withdrawn, proposal_0, proposal_1 FROM queries WHERE qid = ?", (qid,)
            ).fetchone()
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
            existing = conn.execute(f"SELECT {_LABEL_COLUMNS} FROM labels WHERE qid = ?", (qid,)).fetchone()
            if existing is not None:
                stored = _label(existing)
                if (stored.choice, stored.explanation_0, stored.explanation_1, stored.annotated, stored.labeller) == (
                    choice,
                    masks[0],
                    masks[1],
                    is_annotated,
                    labeller,
                ):
                    # The same answer again: a retry of one committed before its reply was lost.
                    return dataclasses.replace(stored, repeated=True)
                raise QueryConflict(f"query {qid} is already answered ({existing[1]}); undo it first to change it.")
            if row[1] is not None:
                raise QueryClosed(f"query {qid} is withdrawn: the run needs no more labels for it; nothing was stored.")
            if choice != "skip":
                room = conn.execute("SELECT value FROM run WHERE key = 'room'").fetchone()
                waiting = conn.execute(
                    "SELECT COUNT(*) FROM labels WHERE consumed IS NULL AND choice != 'skip'"
                ).fetchone()[0]
                if room is not None and waiting >= room[0]:
                    raise QueryClosed(
                        f"the run can store no more labels: {waiting} answers already wait for the "
                        f"trainer, as many as its store has room for; nothing was stored."
                    )
            now = time.time()
            shown = conn.execute("SELECT first FROM shown WHERE qid = ? AND labeller = ?", (qid, labeller)).fetchone()
            proposed = None if row[2] is None else _mask_list(row[2]) + _mask_list(row[3])
            p_shown = proposed is not None and proposals_shown is not False  # none to show: none shown
            final = masks[0] + masks[1]
            kept, removed, added = _proposal_counts(
                proposed if proposed is not None and p_shown else [False] * 2 * T, final
            )
            conn.execute(
                "INSERT INTO labels (qid, choice, preference, explanation_0, explanation_1, annotated, labeller, created,"
                " shown, toggles, proposals_shown, proposals_kept, proposals_removed, marks_added)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    qid,
                    choice,
                    CHOICES[choice],
                    _mask_str(masks[0]),
                    _mask_str(masks[1]),
                    int(is_annotated),
                    labeller,
                    now,
                    None if shown is None else shown[0],
                    toggles,
                    int(p_shown),
                    kept,
                    removed,
                    added,
                ),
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
                f"SELECT {_LABEL_COLUMNS} FROM labels WHERE labeller = ? ORDER BY created DESC, rowid DESC LIMIT 1",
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


_LABEL_COLUMNS = "qid, choice, preference, explanation_0, explanation_1, annotated, labeller, created, consumed"


def _proposal_counts(proposed: list[bool], final: list[bool]) -> tuple[int, int, int]:
    """(proposed steps kept, proposed steps removed, steps marked that were not proposed)."""
    kept = sum(p and f for p, f in zip(proposed, final))
    return kept, sum(proposed) - kept, sum(final) - kept


def _write_room(conn, room: int | None) -> None:
    if room is None:
        conn.execute("DELETE FROM run WHERE key = 'room'")
    else:
        conn.execute("INSERT OR REPLACE INTO run (key, value) VALUES ('room', ?)", (int(room),))


def _label(row) -> Label:
    qid, choice, pref, e0, e1, annotated, labeller, created, consumed = row
    return Label(qid, choice, pref, _mask_list(e0), _mask_list(e1), bool(annotated), labeller, created, consumed)
