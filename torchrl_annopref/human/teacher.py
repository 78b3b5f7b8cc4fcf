"""``HumanTeacher``: a teacher whose labels come from people using the web app."""

from __future__ import annotations

import os
import time
from collections.abc import Callable

from tensordict import TensorDict, TensorDictBase

from torchrl_annopref.data.keys import PreferenceKeys
from torchrl_annopref.human.queue import QueryQueue

__all__ = ["HumanTeacher"]


class HumanTeacher:
    """Publishes queries to the run directory and returns the labels people gave.

    Called like a :class:`~torchrl_annopref.ScriptedTeacher`:
    ``labelled = teacher(queries)`` with ``queries`` a TensorDict ``[N]`` in the
    PreferenceBuffer layout (plus ``("segment_i","physics")`` for rendering);
    the result is ready for :meth:`PreferenceBuffer.extend` (batch ``[n]``,
    ``n`` may be 0; skipped queries are never in it). Each label is returned
    exactly once, across calls and across restarts of the trainer.

    :class:`~torchrl_annopref.PreferenceFeedback` calls :meth:`label_round` instead, with the
    round's number: a round is published once, so a trainer killed while a round waits and
    resumed from the checkpoint before it takes up the same queries and the answers given
    to them, before or during the downtime, and never asks more queries than its budget.
    With ``buffer``, each call takes at most what the buffer has room for (the rest stays
    in the queue for a later call), and the app is told that room, so it refuses an answer
    the trainer could not store before storing it; :meth:`finish` ends the run's asking.

    Args:
        run_dir: the run directory the app serves (``python -m torchrl_annopref.human RUN_DIR``).

    Keyword Args:
        env_name: dm_control ``domain-task`` used to render, e.g. ``"walker-walk"``.
        wait: ``True`` blocks until every query of this call is answered (labelled or
            skipped) or ``timeout`` passes; ``False`` returns at once with whatever labels
            have arrived so far (from this call or earlier ones).
        timeout: seconds to wait (``None``: no limit). On timeout the labels that arrived are
            returned and the rest stay pending; they come back from a later call.
        min_labels: with ``wait``, return as soon as this many new labels are in.
        poll_interval: seconds between looks at the queue while waiting.
        buffer: optional PreferenceBuffer; labels are added to it, with their query ids, in the
            same transaction that marks them consumed: a failed ``extend`` consumes nothing, and
            a trainer killed between the buffer's save and the queue's commit stores no label
            twice (:meth:`QueryQueue.consume`).
        fps: playback rate the page uses.
        keys: the names of the queries' entries, as :class:`QueryQueue`'s (default ``PreferenceKeys()``).
        proposer: writes the steps the reward model proposes to mark into the queries
            (``("segment_i","proposal")`` ``[N,T]`` bool: a :class:`~torchrl_annopref.teachers.MarkProposer`
            over the ensemble being trained); the page shows them pre-marked, the person keeps, removes
            or adds, and the queue keeps both (:meth:`QueryQueue.label_costs`). :meth:`label_round` uses
            it from round 1 on: in round 0 the model has learned nothing to propose.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        *,
        env_name: str | None = None,
        wait: bool = True,
        timeout: float | None = None,
        min_labels: int | None = None,
        poll_interval: float = 1.0,
        buffer=None,
        fps: float = 20.0,
        keys: PreferenceKeys | None = None,
        proposer: Callable[[TensorDictBase], TensorDictBase] | None = None,
    ):
        self.queue = QueryQueue(run_dir, env_name=env_name, fps=fps, keys=keys)
        self.proposer = proposer
        self.wait, self.timeout, self.min_labels = wait, timeout, min_labels
        self.poll_interval = poll_interval
        self.buffer = buffer
        self.last_query_ids: list[str] = []

    @property
    def keys(self) -> PreferenceKeys:
        return self.queue.keys

    def publish(self, queries: TensorDictBase, round_index: int | None = None) -> list[str]:
        """Publishes ``queries`` (``[N]``) to the app; with ``round_index``, once per round
        (:meth:`QueryQueue.publish`). Returns their ids."""
        if self.buffer is not None:  # before the queries are offered: the app knows what it may accept
            self.queue.set_room(self.buffer.capacity - len(self.buffer))
        self.last_query_ids = self.queue.publish(queries, round_index=round_index)
        return self.last_query_ids

    def collect(self) -> TensorDict:
        """Every label not consumed yet (no waiting), at most what ``buffer`` has room for."""
        return self.queue.consume(buffer=self.buffer)

    def __call__(self, queries: TensorDictBase | None = None) -> TensorDict:
        """Publishes ``queries``, waits as the options say, returns every label not consumed yet."""
        return self._ask(queries, None)

    def label_round(self, queries: TensorDictBase, round_index: int) -> TensorDict:
        """A call of the teacher for the trainer's round ``round_index`` (from 0): the queries of a round
        already published (by this run before a crash) are taken up instead of ``queries``; from
        round 1 on, with a ``proposer``, they carry its proposed marks."""
        if self.proposer is not None and round_index > 0 and queries.numel() and not self.queue.round_ids(round_index):
            queries = self.proposer(queries)
        return self._ask(queries, round_index)

    def finish(self) -> TensorDict:
        """The run wants no more labels: stores the answers not consumed yet (into ``buffer``, up to
        its room) and withdraws the queries still unanswered, in one transaction; the app then
        offers them no more and says the run needs no more labels (:meth:`QueryQueue.finish`)."""
        return self.queue.finish(buffer=self.buffer)

    def _ask(self, queries: TensorDictBase | None, round_index: int | None) -> TensorDict:
        qids = self.publish(queries, round_index) if queries is not None and queries.numel() else []
        if self.wait and qids:
            deadline = None if self.timeout is None else time.monotonic() + self.timeout
            while True:
                states = self.queue.status_of(qids).values()
                answered = sum(s != "pending" for s in states)
                labelled = sum(s == "labelled" for s in states)
                if answered == len(qids) or (self.min_labels is not None and labelled >= self.min_labels):
                    break
                if deadline is not None and time.monotonic() >= deadline:
                    break
                time.sleep(
                    self.poll_interval
                    if deadline is None
                    else max(0.0, min(self.poll_interval, deadline - time.monotonic()))
                )
        return self.collect()

    @property
    def counts(self) -> dict:
        return self.queue.counts()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(run_dir={str(self.queue.run_dir)!r}, wait={self.wait}, timeout={self.timeout})"
