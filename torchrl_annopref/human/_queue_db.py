"""The queue's SQLite database: its tables, the migration of an older one, connections and transactions,
and how tensors and masks are stored in its rows."""

from __future__ import annotations

import io
import re
import sqlite3
from contextlib import contextmanager
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

HUMAN_DIR = "human"
DB_FILE = "queue.sqlite"
#: query ids are 32 lowercase hex digits (uuid4); anything else is refused before any lookup.
QUERY_ID_RE = re.compile(r"^[0-9a-f]{32}$")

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


def create(path: Path) -> None:
    """Opens (creating it if needed) the database at ``path`` in WAL mode, with every table and column."""
    with connect(path) as conn:
        conn.execute("PRAGMA journal_mode=WAL")
        conn.executescript(_SCHEMA)
    _migrate(path)


def _migrate(path: Path) -> None:
    """Adds the columns an older database lacks (NULL in its rows: no round, not withdrawn); nothing is lost."""

    def missing(conn):
        return [
            (table, name, kind)
            for table, columns in _ADDED_COLUMNS.items()
            for name, kind in columns.items()
            if name not in {row[1] for row in conn.execute(f"PRAGMA table_info({table})")}
        ]

    with connect(path) as conn:
        if not missing(conn):
            return
    with connect(path, write=True) as conn:  # looked at again: another process may have migrated meanwhile
        for table, name, kind in missing(conn):
            conn.execute(f"ALTER TABLE {table} ADD COLUMN {name} {kind}")


@contextmanager
def connect(path: Path, *, write: bool = False):
    """A connection to the database; with ``write``, inside one transaction (``BEGIN IMMEDIATE``: it takes the
    write lock at once), committed when the block ends and rolled back if it raises."""
    conn = sqlite3.connect(path, timeout=30.0, isolation_level=None)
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


def write_room(conn, room: int | None) -> None:
    """Records how many more labels the trainer can store (``None``: no limit)."""
    if room is None:
        conn.execute("DELETE FROM run WHERE key = 'room'")
    else:
        conn.execute("INSERT OR REPLACE INTO run (key, value) VALUES ('room', ?)", (int(room),))


def mask_str(mask) -> str:
    """A mask as stored: one character a step, ``"1"`` where marked."""
    return "".join("1" if bool(m) else "0" for m in mask)


def mask_list(s: str) -> list[bool]:
    return [c == "1" for c in s]


def to_blob(td: TensorDictBase) -> bytes:
    """A query's tensors as stored: a ``torch.save``'d dict of CPU tensors by ``/``-joined key."""
    flat = {"/".join(k): v.detach().cpu().clone() for k, v in td.items(include_nested=True, leaves_only=True)}
    buf = io.BytesIO()
    torch.save(flat, buf)
    return buf.getvalue()


def from_blob(blob: bytes) -> TensorDict:
    flat = torch.load(io.BytesIO(blob), weights_only=True)
    td = TensorDict({}, batch_size=[])
    for k, v in flat.items():
        td[tuple(k.split("/"))] = v
    return td
