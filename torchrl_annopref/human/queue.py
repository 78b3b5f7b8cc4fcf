"""The run-directory exchange between a training loop and the labelling app.

The trainer *publishes* pending queries and *consumes* labelled ones; the web
app (another process, possibly started later or restarted) lists, renders and
labels them. Everything goes through one SQLite database in WAL mode,
``RUN_DIR/human/queue.sqlite``: a label is committed there before the page is
told it was saved, and it survives restarts of either side.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from tensordict import TensorDict, TensorDictBase

from torchrl_annopref._utils import check_int
from torchrl_annopref.data.keys import PreferenceKeys, resolve_keys
from torchrl_annopref.human import _queue_answers as answers
from torchrl_annopref.human._queue_answers import (
    CHOICES,
    LABEL_COLUMNS,
    Label,
    QueryClosed,
    QueryConflict,
    parse_preference,
)
from torchrl_annopref.human._queue_consume import consume_in
from torchrl_annopref.human._queue_db import (
    DB_FILE,
    HUMAN_DIR,
    QUERY_ID_RE,
    connect,
    create,
    from_blob,
    mask_list,
    write_room,
)
from torchrl_annopref.human._queue_publish import PROPOSAL as PROPOSAL  # the entries a query's segments hold,
from torchrl_annopref.human._queue_publish import SEGMENTS as SEGMENTS  # for the importers of this module
from torchrl_annopref.human._queue_publish import checked_pending, insert_round, pending_rows

__all__ = ["QueryQueue", "Label", "QueryConflict", "QueryClosed", "QUERY_ID_RE", "CHOICES", "parse_preference"]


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
        create(self.path)

    def _connect(self, *, write: bool = False):
        return connect(self.path, write=write)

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
        queries, T, proposals = checked_pending(queries, self.keys)
        render = {"env_name": env_name or self.env_name, "fps": float(fps or self.fps)}
        if round_index is not None:
            check_int("round_index", round_index, low=0)
        # The rows (and their blobs) are made outside the transaction: it holds the write lock.
        rows = pending_rows(queries, T, proposals, render, round_index)
        with self._connect(write=True) as conn:
            return insert_round(conn, rows, round_index)

    def round_ids(self, round_index: int) -> list[str]:
        """The ids of the queries published as round ``round_index`` (oldest first; empty if none)."""
        with self._connect() as conn:
            return [r[0] for r in conn.execute("SELECT qid FROM queries WHERE round = ? ORDER BY seq", (round_index,))]

    def set_room(self, room: int | None) -> None:
        """How many more labels the trainer can store (``None``: no limit). The app refuses an answer
        that would leave more unconsumed labels than that, before storing it (:meth:`add_label`)."""
        with self._connect(write=True) as conn:
            write_room(conn, room)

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
            out = consume_in(conn, self.keys, None, buffer, None)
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
            return consume_in(conn, self.keys, max_labels, buffer, query_ids)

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
            "data": from_blob(row[3]),
            "proposals": None if row[4] is None else [mask_list(row[4]), mask_list(row[5])],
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
        with self._connect() as conn:
            return answers.label_costs(conn)

    def label(self, qid: str) -> Label | None:
        with self._connect() as conn:
            row = conn.execute(f"SELECT {LABEL_COLUMNS} FROM labels WHERE qid = ?", (qid,)).fetchone()
        return None if row is None else answers.label_from_row(row)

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
            T, withdrawn, proposal_0, proposal_1 = row
            masks, is_annotated = answers.checked_marks(choice, explanation_0, explanation_1, annotated, T)
            answer = (choice, masks[0], masks[1], is_annotated, labeller)
            repeated = answers.stored_answer(conn, qid, answer)
            if repeated is not None:
                return repeated
            answers.check_open(conn, qid, withdrawn, choice)
            proposed = None if proposal_0 is None else mask_list(proposal_0) + mask_list(proposal_1)
            return answers.insert_label(conn, qid, answer, proposed, toggles, proposals_shown)

    def undo_last(self, labeller: str) -> Label:
        """Withdraws ``labeller``'s most recent answer, if the trainer has not consumed it.

        Only the very last answer of that labeller is considered (no walking
        back past a consumed one). The withdrawn answer is kept in the
        ``undone`` table for the record and the query becomes pending again.
        Raises ``LookupError`` when there is nothing to undo and
        :class:`QueryConflict` when the last answer was already consumed.
        """
        with self._connect(write=True) as conn:
            return answers.undo_last(conn, labeller)
