"""A feedback round's labelling: select queries, have them labelled and marked, store them."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from tensordict import TensorDictBase

from torchrl_annopref._utils import check_int
from torchrl_annopref.data import PreferenceBuffer, TrajectoryBuffer
from torchrl_annopref.queries import SELECTION_METHODS, sample_queries
from torchrl_annopref.reward import RewardModelEnsemble
from torchrl_annopref.teachers import ScriptedTeacher

__all__ = ["LabellingStep"]


class LabellingStep:
    """Select → teach → mark → store: the labelling of one feedback round.

    Called as ``labelling(num_queries, round_index)``, it

    1. updates the teacher's skip/equal thresholds (a teacher with ``update_thresholds``,
       such as :class:`~torchrl_annopref.ScriptedTeacher`) from the pool's last 10 finished
       episodes, as B-Pref does (``update_thresholds=False``: the teacher's as they are);
    2. draws ``num_queries`` segment pairs from ``query_pool`` with
       :func:`~torchrl_annopref.sample_queries`: ``first_selection`` in round 0 (the ensemble
       knows nothing yet), ``selection`` after, ``large_batch`` candidates scored per query kept;
    3. has ``teacher`` label them (``teacher.label_round(queries, round_index)`` where it has
       one, else ``teacher(queries)``; it may skip some) and, if given, ``oracle`` mark steps
       of the labelled ones;
    4. stores them in ``preference_buffer``, unless the teacher stores its labels itself (its
       ``buffer`` is ``preference_buffer``, as a :class:`~torchrl_annopref.human.HumanTeacher`'s).

    It returns how many labels the round added. ``labels_counted`` is the buffer's length
    after the last round: labels already stored when the step is built are earlier labels.
    A buffer that holds more than ``labels_counted`` when a round starts holds the labels of
    a round that a dead run stored before its state was saved: they are used, not asked again,
    and the round's draws are made again and dropped (a scripted teacher and the oracle label
    them again, unstored), so every random stream goes on as in the uninterrupted run. A teacher
    that stores its labels itself is asked in every round: a human teacher's ``label_round``
    takes up the queries of a round a dead run published, with their answers (docs/human.md).

    Queries and labels are TensorDicts ``[num_queries]`` of the pool's schema
    (``query_pool.keys``): ``segment_0`` / ``segment_1`` ``[num_queries, T]`` with the
    observation, action, true reward and ``explanation`` (the marks), ``preference``
    ``[num_queries]`` and ``annotated`` ``[num_queries]``.

    :meth:`state_dict`: ``{"labels_counted": int, "teacher": ..., "oracle": ...}``, the
    ``state_dict()`` of the teacher and of the oracle (``None`` for one without).

    Args:
        query_pool: the episodes queries are drawn from.
        reward_model: scores candidates for the informative selections.
        teacher: labels queries: a :class:`~torchrl_annopref.ScriptedTeacher`, a
            :class:`~torchrl_annopref.human.HumanTeacher`, or any callable
            ``queries -> labelled queries``.
        preference_buffer: where labels are stored.

    Keyword Args:
        oracle: marks steps of labelled queries (e.g. :class:`~torchrl_annopref.GroundTruthOracle`),
            any callable ``labelled -> marked``; ``None``: preferences only.
        selection / first_selection (str): query selection methods. Defaults
            ``"disagreement"`` / ``"uniform"``.
        large_batch (int): candidates scored per query kept. Default 10 (B-Pref).
        max_episode_steps (int, optional): the env's episode length, for the teacher's
            thresholds; default: the longest episode in the pool.
        update_thresholds (bool): step 1. Default True.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_annopref import (GroundTruthOracle, PreferenceBuffer, RewardModelEnsemble,
        ...     ScriptedTeacher, TrajectoryBuffer)
        >>> from torchrl_annopref.hooks import LabellingStep
        >>> pool = TrajectoryBuffer(10, segment_length=5, seed=0)
        >>> done = (torch.arange(100) % 25 == 24).unsqueeze(-1)  # four episodes of 25 steps
        >>> pool.extend(TensorDict({"observation": torch.randn(100, 3), "action": torch.rand(100, 1),
        ...     "next": {"reward": torch.randn(100, 1), "done": done}}, [100]))
        >>> buffer = PreferenceBuffer(20)
        >>> labelling = LabellingStep(pool, RewardModelEnsemble(3, 1, num_cells=8, depth=1, seed=0),
        ...     ScriptedTeacher.from_preset("oracle", seed=0), buffer, oracle=GroundTruthOracle(seed=0))
        >>> labelling(8, round_index=0), labelling(4, round_index=1), len(buffer), buffer.num_annotated
        (8, 4, 12, 12)
        >>> buffer[:]["segment_0", "explanation"].shape  # [labels, T]
        torch.Size([12, 5])
    """

    def __init__(
        self,
        query_pool: TrajectoryBuffer,
        reward_model: RewardModelEnsemble,
        teacher: Callable[[TensorDictBase], TensorDictBase],
        preference_buffer: PreferenceBuffer,
        *,
        oracle: Callable[[TensorDictBase], TensorDictBase] | None = None,
        selection: str = "disagreement",
        first_selection: str = "uniform",
        large_batch: int = 10,
        max_episode_steps: int | None = None,
        update_thresholds: bool = True,
    ):
        for name, method in (("selection", selection), ("first_selection", first_selection)):
            if method not in SELECTION_METHODS:
                raise ValueError(f"{name} must be one of {SELECTION_METHODS}, got {method!r}.")
        check_int("large_batch", large_batch)
        if max_episode_steps is not None:
            check_int("max_episode_steps", max_episode_steps)
        if not isinstance(update_thresholds, bool):
            raise TypeError(f"update_thresholds must be a bool, got {update_thresholds!r}.")
        self.query_pool, self.reward_model, self.preference_buffer = query_pool, reward_model, preference_buffer
        self.teacher: Any = teacher  # any callable; its state is saved where it has one
        self.oracle: Any = oracle
        self.selection, self.first_selection, self.large_batch = selection, first_selection, large_batch
        self.max_episode_steps, self.update_thresholds = max_episode_steps, update_thresholds
        self.labels_counted = len(preference_buffer)

    @property
    def stores_itself(self) -> bool:
        """The teacher stores its labels in ``preference_buffer`` itself (its ``buffer`` is it)."""
        return getattr(self.teacher, "buffer", None) is self.preference_buffer

    def __call__(self, num_queries: int, round_index: int) -> int:
        """Labels round ``round_index`` (an int >= 0) of ``num_queries`` queries; returns the labels it stored."""
        check_int("num_queries", num_queries)
        check_int("round_index", round_index, low=0)
        before = self.labels_counted
        if self.stores_itself:
            # Asked whatever the buffer holds: a teacher with label_round takes up the queries of a round a dead
            # run published and stores each answer once; the labels that run stored are kept, not asked again.
            self._label(num_queries, round_index)
        elif len(self.preference_buffer) == self.labels_counted:
            labelled = self._label(num_queries, round_index)
            assert labelled is not None  # None only with simulated_only
            if len(labelled):
                self.preference_buffer.extend(labelled)
        else:
            # A run stored this round's labels and died: they are used, not asked again, and the round's draws
            # are made again and dropped, so the streams go on as the dead run's did (else the next round repeats
            # this round's draws and asks some of its queries twice). Only a scripted teacher labels again.
            self._label(num_queries, round_index, simulated_only=True)
        self.labels_counted = len(self.preference_buffer)
        return self.labels_counted - before

    def _label(self, num_queries: int, round_index: int, simulated_only: bool = False) -> TensorDictBase | None:
        """Draws ``num_queries`` queries, labels and marks them; ``simulated_only``: draws them, and labels
        and marks them only with a :class:`~torchrl_annopref.ScriptedTeacher` (returns None otherwise)."""
        pool = self.query_pool
        if self.update_thresholds and hasattr(self.teacher, "update_thresholds") and pool.episode_returns().numel():
            episode_steps = self.max_episode_steps or max(len(ep) for ep in pool.episodes())
            self.teacher.update_thresholds(pool.mean_episode_return(last=10), pool.segment_length, episode_steps)
        method = self.first_selection if round_index == 0 else self.selection
        queries = sample_queries(pool, self.reward_model, num_queries, method, large_batch=self.large_batch)
        if simulated_only and not isinstance(self.teacher, ScriptedTeacher):
            return None
        if hasattr(self.teacher, "label_round"):  # a round is published once, whatever crashes and resumes
            labelled = self.teacher.label_round(queries, round_index)
        else:
            labelled = self.teacher(queries)
        return labelled if self.oracle is None or not len(labelled) else self.oracle(labelled)

    def finish(self) -> int:
        """The run wants no more labels: a teacher with ``finish`` (the
        :class:`~torchrl_annopref.human.HumanTeacher`) stores the answers that arrived since the last
        round and withdraws the queries still unanswered. Returns how many labels it stored."""
        before = len(self.preference_buffer)
        if hasattr(self.teacher, "finish"):
            self.teacher.finish()
        self.labels_counted = len(self.preference_buffer)
        return self.labels_counted - before

    def state_dict(self) -> dict[str, Any]:
        return {
            "labels_counted": self.labels_counted,
            "teacher": self.teacher.state_dict() if hasattr(self.teacher, "state_dict") else None,
            "oracle": self.oracle.state_dict() if hasattr(self.oracle, "state_dict") else None,
        }

    def check_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Raises, changing nothing, if ``state_dict`` cannot be this step's: it counted more stored labels
        than the preference buffer holds (it belongs to another buffer)."""
        if state_dict["labels_counted"] > len(self.preference_buffer):
            raise ValueError(
                f"this state counted {state_dict['labels_counted']} stored labels but the preference buffer holds "
                f"{len(self.preference_buffer)}: it belongs to another preference buffer."
            )

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`; labels stored beyond its count are those of a round a dead run stored."""
        self.check_state_dict(state_dict)
        self.labels_counted = state_dict["labels_counted"]
        if hasattr(self.teacher, "load_state_dict"):
            self.teacher.load_state_dict(state_dict["teacher"])
        if hasattr(self.oracle, "load_state_dict"):
            self.oracle.load_state_dict(state_dict["oracle"])
