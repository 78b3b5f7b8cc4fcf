"""When a feedback round is due and how many queries it asks: PEBBLE's schedule."""

from __future__ import annotations

from torchrl_annopref._utils import check_int

__all__ = ["FeedbackSchedule"]


class FeedbackSchedule:
    """PEBBLE's feedback schedule, counted in collected frames.

    The first round is due once ``start_frames`` frames are collected (PEBBLE: after
    the seed and state-entropy pre-training steps), each later one ``every`` frames
    after the frame count at which the previous round ran (not on a fixed grid
    ``start_frames + k * every``: a loop whose batches do not divide ``every`` runs
    each round at the end of the first batch that reaches its due frame, and the next
    one is counted from there). A round asks ``per_round`` queries, the last one what
    is left of ``max_queries``; then the schedule is :attr:`done`.

    Counters (all in :meth:`state_dict`, a dict of four ints, ``"frames"``,
    ``"next_round"``, ``"rounds"``, ``"queries_asked"``): ``frames`` collected,
    ``next_round`` (the frame count at which the next round is due), ``rounds`` run and
    ``queries_asked``.

    Keyword Args:
        start_frames (int): frames before the first round. Default 0.
        every (int): frames between rounds. Default 20,000 (the paper).
        max_queries (int): queries asked in all (B-Pref's total feedback). Default 700.
        per_round (int): queries per round. Default 70.

    Examples:
        >>> from torchrl_annopref.hooks import FeedbackSchedule
        >>> schedule = FeedbackSchedule(start_frames=40, every=30, max_queries=25, per_round=10)
        >>> ran = []
        >>> for _ in range(8):  # batches of 25 frames
        ...     schedule.count(25)
        ...     if schedule.due:
        ...         ran.append((schedule.frames, schedule.round_size()))
        ...         schedule.round_ran(ran[-1][1])
        >>> ran  # due at 40, 80 and 130; each run at the end of the batch that reaches it
        [(50, 10), (100, 10), (150, 5)]
        >>> schedule.done, schedule.state_dict()
        (True, {'frames': 200, 'next_round': 180, 'rounds': 3, 'queries_asked': 25})
    """

    def __init__(self, *, start_frames: int = 0, every: int = 20_000, max_queries: int = 700, per_round: int = 70):
        for name, value in (("every", every), ("max_queries", max_queries), ("per_round", per_round)):
            check_int(name, value)
        self.every, self.max_queries, self.per_round = int(every), int(max_queries), int(per_round)
        self.frames = 0
        self.next_round = check_int("start_frames", start_frames, low=0)
        self.rounds = 0
        self.queries_asked = 0

    @property
    def done(self) -> bool:
        """Every query of the budget has been asked."""
        return self.queries_asked >= self.max_queries

    @property
    def due(self) -> bool:
        """Whether a round is due (the budget is not spent and ``next_round`` frames are collected)."""
        return not self.done and self.frames >= self.next_round

    def count(self, frames: int) -> None:
        """Counts ``frames`` more collected frames (an int >= 0)."""
        self.frames += check_int("frames", frames, low=0)

    def round_size(self) -> int:
        """The queries the next round asks: ``per_round``, or what is left of the budget."""
        if self.done:
            raise RuntimeError(
                f"the feedback budget is spent: {self.queries_asked} of {self.max_queries} queries asked."
            )
        return min(self.per_round, self.max_queries - self.queries_asked)

    def round_ran(self, queries: int) -> None:
        """Records a round that asked ``queries`` queries now; the next is due ``every`` frames from now."""
        self.queries_asked += check_int("queries", queries, low=0)
        self.rounds += 1
        self.next_round = self.frames + self.every

    def state_dict(self) -> dict[str, int]:
        return {
            "frames": self.frames,
            "next_round": self.next_round,
            "rounds": self.rounds,
            "queries_asked": self.queries_asked,
        }

    def load_state_dict(self, state_dict: dict[str, int]) -> None:
        missing = [key for key in self.state_dict() if key not in state_dict]
        if missing:
            raise KeyError(f"this FeedbackSchedule state lacks {missing}: it is not a FeedbackSchedule.state_dict().")
        for key in ("frames", "next_round", "rounds", "queries_asked"):
            setattr(self, key, int(state_dict[key]))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(frames={self.frames}, next_round={self.next_round}, rounds={self.rounds}, "
            f"queries_asked={self.queries_asked}/{self.max_queries}, every={self.every}, per_round={self.per_round})"
        )
