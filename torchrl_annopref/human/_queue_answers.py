"""A person's answers: what an answer may be, storing it once (or refusing it before anything is stored),
withdrawing it, and what it cost."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

from torchrl_annopref.human._queue_db import mask_list, mask_str

#: the four answers; ``preference`` is P(segment_1 ≻ segment_0) as in the PreferenceBuffer.
CHOICES = {"left": 0.0, "right": 1.0, "equal": 0.5, "skip": None}
_PREF_TO_CHOICE = {0.0: "left", 1.0: "right", 0.5: "equal"}
LABEL_COLUMNS = "qid, choice, preference, explanation_0, explanation_1, annotated, labeller, created, consumed"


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


def label_from_row(row) -> Label:
    """A :class:`Label` from a row of :data:`LABEL_COLUMNS`."""
    qid, choice, pref, e0, e1, annotated, labeller, created, consumed = row
    return Label(qid, choice, pref, mask_list(e0), mask_list(e1), bool(annotated), labeller, created, consumed)


def checked_marks(choice: str, explanation_0, explanation_1, annotated: bool | None, T: int) -> tuple[list, bool]:
    """The answer's two masks (``T`` booleans each; all-False when omitted or skipped) and whether it is
    annotated: marked, or ``annotated=True``; ``annotated=False`` with marks is refused."""
    masks = []
    for name, mask in (("explanation_0", explanation_0), ("explanation_1", explanation_1)):
        mask = [False] * T if mask is None else [bool(m) for m in mask]
        if len(mask) != T:
            raise ValueError(f"{name} must have one entry per step (T={T}), got {len(mask)}.")
        masks.append(mask)
    marked = any(masks[0]) or any(masks[1])
    if choice == "skip":
        return [[False] * T, [False] * T], False
    if annotated is False and marked:
        raise ValueError("annotated=False contradicts the marked steps; omit it or clear the marks.")
    return masks, bool(marked or annotated)


def stored_answer(conn, qid: str, answer: tuple) -> Label | None:
    """The label already stored for ``qid`` if it is ``answer`` (``(choice, mask_0, mask_1, annotated,
    labeller)``: a retry of one committed before its reply was lost), None if there is none;
    :class:`QueryConflict` if it is another answer."""
    existing = conn.execute(f"SELECT {LABEL_COLUMNS} FROM labels WHERE qid = ?", (qid,)).fetchone()
    if existing is None:
        return None
    stored = label_from_row(existing)
    if (stored.choice, stored.explanation_0, stored.explanation_1, stored.annotated, stored.labeller) == answer:
        return dataclasses.replace(stored, repeated=True)
    raise QueryConflict(f"query {qid} is already answered ({existing[1]}); undo it first to change it.")


def check_open(conn, qid: str, withdrawn: float | None, choice: str) -> None:
    """:class:`QueryClosed` if the run wants no more answers to ``qid``: it was withdrawn, or (but for a skip)
    as many answers as the trainer's store has room for already wait for it."""
    if withdrawn is not None:
        raise QueryClosed(f"query {qid} is withdrawn: the run needs no more labels for it; nothing was stored.")
    if choice == "skip":
        return
    room = conn.execute("SELECT value FROM run WHERE key = 'room'").fetchone()
    waiting = conn.execute("SELECT COUNT(*) FROM labels WHERE consumed IS NULL AND choice != 'skip'").fetchone()[0]
    if room is not None and waiting >= room[0]:
        raise QueryClosed(
            f"the run can store no more labels: {waiting} answers already wait for the "
            f"trainer, as many as its store has room for; nothing was stored."
        )


def insert_label(conn, qid: str, answer: tuple, proposed: list | None, toggles, proposals_shown) -> Label:
    """Stores ``answer`` (as :func:`stored_answer`'s) with its cost, in ``conn``'s transaction."""
    choice, mask_0, mask_1, annotated, labeller = answer
    now = time.time()
    shown = conn.execute("SELECT first FROM shown WHERE qid = ? AND labeller = ?", (qid, labeller)).fetchone()
    p_shown = proposed is not None and proposals_shown is not False  # none to show: none shown
    final = mask_0 + mask_1
    kept, removed, added = _proposal_counts(
        proposed if proposed is not None and p_shown else [False] * len(final), final
    )
    conn.execute(
        "INSERT INTO labels (qid, choice, preference, explanation_0, explanation_1, annotated, labeller, created,"
        " shown, toggles, proposals_shown, proposals_kept, proposals_removed, marks_added)"
        " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        (
            *(qid, choice, CHOICES[choice], mask_str(mask_0), mask_str(mask_1), int(annotated), labeller, now),
            *(None if shown is None else shown[0], toggles, int(p_shown), kept, removed, added),
        ),
    )
    return Label(qid, choice, CHOICES[choice], mask_0, mask_1, annotated, labeller, now, None)


def _proposal_counts(proposed: list[bool], final: list[bool]) -> tuple[int, int, int]:
    """(proposed steps kept, proposed steps removed, steps marked that were not proposed)."""
    kept = sum(p and f for p, f in zip(proposed, final))
    return kept, sum(proposed) - kept, sum(final) - kept


def undo_last(conn, labeller: str) -> Label:
    """Withdraws ``labeller``'s most recent answer in ``conn``'s transaction, keeping it in ``undone``."""
    row = conn.execute(
        f"SELECT {LABEL_COLUMNS} FROM labels WHERE labeller = ? ORDER BY created DESC, rowid DESC LIMIT 1",
        (labeller,),
    ).fetchone()
    if row is None:
        raise LookupError("nothing to undo for this labeller.")
    label = label_from_row(row)
    if label.consumed is not None:
        raise QueryConflict(f"the last answer (query {label.qid}) was already consumed by the trainer.")
    conn.execute(
        "INSERT INTO undone (qid, choice, explanation_0, explanation_1, labeller, created, undone)"
        " VALUES (?, ?, ?, ?, ?, ?, ?)",
        (label.qid, label.choice, row[3], row[4], labeller, label.created, time.time()),
    )
    conn.execute("DELETE FROM labels WHERE qid = ?", (label.qid,))
    return label


def label_costs(conn) -> list[dict]:
    """What each answer cost (as :meth:`QueryQueue.label_costs`), oldest answer first."""
    sql = (
        "SELECT l.qid, q.round, l.labeller, l.choice, l.shown, l.created, l.explanation_0, l.explanation_1, "
        "l.toggles, l.proposals_shown, q.proposal_0, q.proposal_1, l.proposals_kept, l.proposals_removed, "
        "l.marks_added FROM labels l JOIN queries q ON q.qid = l.qid ORDER BY l.created, l.rowid"
    )
    out = []
    for (
        qid,
        rnd,
        labeller,
        choice,
        shown,
        answered,
        e0,
        e1,
        toggles,
        p_shown,
        p0,
        p1,
        kept,
        removed,
        added,
    ) in conn.execute(sql).fetchall():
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
