"""From per-step scores to step marks, the way a person gives them, and the random-marks control.

:class:`MarkRestrictions` turns the scores an oracle gives every step of a
segment into boolean marks: few marks, possibly grouped into a few contiguous
spans, with missed and stray marks. :class:`RandomMarks` moves given marks to
random steps. ``docs/teachers.md`` explains how a mask is made, step by step.
"""

from __future__ import annotations

import math

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_annopref._utils import check_int, check_number, make_generator
from torchrl_annopref.data.keys import PreferenceKeys, resolve_keys

__all__ = ["MarkRestrictions", "RandomMarks"]


class MarkRestrictions:
    """Turns per-step scores into marks, with the restrictions a human has.

    1. **count**: ``k = max(1, round_half_up(fraction * T))`` marks, capped at
       ``max_marks`` (either may be ``None``, not both).
    2. **placement**: the k highest-scoring steps; with ``num_spans`` set, the k
       marks are instead placed in at most ``num_spans`` contiguous runs, choosing
       the runs whose scores sum highest (exact, by dynamic programming).
    3. **misses**: each chosen step is dropped with probability ``miss_prob``.
    4. **strays**: each step not chosen in 2 is marked with probability ``stray_prob``.

    Steps 3–4 share one uniform draw u per step: a chosen step is kept if
    ``u >= miss_prob``, an unchosen one is marked if ``u < stray_prob``.

    Keyword Args:
        fraction (float, optional): share of the T steps to mark, in (0, 1]. Default 0.1.
        max_marks (int, optional): at most this many marks.
        num_spans (int, optional): at most this many contiguous runs of marks.
        miss_prob (float): probability of missing a chosen step. Default 0.
        stray_prob (float): probability of marking an unchosen step. Default 0.
    """

    def __init__(
        self,
        *,
        fraction: float | None = 0.1,
        max_marks: int | None = None,
        num_spans: int | None = None,
        miss_prob: float = 0.0,
        stray_prob: float = 0.0,
    ):
        if fraction is None and max_marks is None:
            raise ValueError("give fraction or max_marks (or both) to fix how many steps are marked.")
        self.fraction = None if fraction is None else check_number("fraction", fraction, 0, 1, low_open=True)
        for name, value in (("max_marks", max_marks), ("num_spans", num_spans)):
            if value is not None:
                check_int(name, value)
        self.max_marks = max_marks
        self.num_spans = num_spans
        self.miss_prob = check_number("miss_prob", miss_prob, 0, 1)
        self.stray_prob = check_number("stray_prob", stray_prob, 0, 1)

    def num_marks(self, segment_length: int) -> int:
        """k, the number of marks chosen in a segment of ``segment_length`` steps."""
        k = segment_length
        if self.fraction is not None:
            k = max(1, math.floor(self.fraction * segment_length + 0.5))
        if self.max_marks is not None:
            k = min(k, self.max_marks)
        return min(k, segment_length)

    def __call__(self, scores: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Marks ``[*B, T]`` bool for scores ``[*B, T]`` (finite; higher = more important).

        ``generator`` drives misses and strays (the global RNG if ``None``).
        """
        if scores.ndim < 1 or scores.shape[-1] < 1:
            raise ValueError(f"scores must have shape [*B, T] with T >= 1, got {tuple(scores.shape)}.")
        if not torch.isfinite(scores).all():
            raise ValueError("scores must be finite.")
        T = scores.shape[-1]
        k = self.num_marks(T)
        flat = scores.reshape(-1, T)
        if self.num_spans is None or self.num_spans >= k:
            chosen = torch.zeros_like(flat, dtype=torch.bool)
            chosen.scatter_(1, flat.topk(k, dim=1).indices, True)
        else:
            chosen = _best_spans(flat, k, self.num_spans)
        if self.miss_prob > 0 or self.stray_prob > 0:
            u = torch.rand(flat.shape, generator=generator).to(flat.device)
            chosen = torch.where(chosen, u >= self.miss_prob, u < self.stray_prob)
        return chosen.reshape(scores.shape)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(fraction={self.fraction}, max_marks={self.max_marks}, "
            f"num_spans={self.num_spans}, miss_prob={self.miss_prob}, stray_prob={self.stray_prob})"
        )


def _best_spans(scores: torch.Tensor, k: int, num_spans: int) -> torch.Tensor:
    """Exactly k marked steps in at most ``num_spans`` runs, maximising the marked scores' sum.

    Dynamic programme over steps, vectorised over rows of ``scores`` ``[M, T]``:
    ``value[:, j, c, m]`` is the best sum with j marks in c runs so far, the current
    step marked (m=1) or not (m=0).
    """
    M, T = scores.shape
    neg = torch.finfo(scores.dtype).min / 4  # "impossible", safe to add scores to
    value = torch.full((M, k + 1, num_spans + 1, 2), neg, dtype=scores.dtype, device=scores.device)
    value[:, 0, 0, 0] = 0.0
    from_unmarked, from_marked = [], []  # back-pointers: the previous step's m
    for t in range(T):
        x = scores[:, t, None, None]
        stay = torch.maximum(value[..., 0], value[..., 1])
        prev_unmarked = value[..., 0] >= value[..., 1]
        new = torch.full_like(value, neg)
        new[..., 0] = stay
        cont = value[:, :-1, 1:, 1]  # extend the current run
        open_ = value[:, :-1, :-1, 0]  # start run c from an unmarked step
        new[:, 1:, 1:, 1] = x + torch.maximum(cont, open_)
        continued = torch.zeros_like(prev_unmarked)
        continued[:, 1:, 1:] = cont > open_
        from_unmarked.append(~prev_unmarked)
        from_marked.append(continued)
        value = new
    final = value[:, k]  # [M, S + 1, 2]
    best = final.reshape(M, -1).argmax(1)
    c, m = best // 2, best % 2
    j = torch.full((M,), k, dtype=torch.long, device=scores.device)
    rows = torch.arange(M, device=scores.device)
    marks = torch.zeros(M, T, dtype=torch.bool, device=scores.device)
    for t in range(T - 1, -1, -1):
        marked = m == 1
        marks[:, t] = marked
        prev_marked = torch.where(marked, from_marked[t][rows, j, c], from_unmarked[t][rows, j, c]).long()
        c = torch.where(marked & (prev_marked == 0), c - 1, c)
        j = torch.where(marked, j - 1, j)
        m = prev_marked
    return marks


class RandomMarks(TensorDictModuleBase):
    """The "random marks" control: moves every segment's marks to random steps.

    Each segment keeps its number of marks, placed uniformly at random
    without replacement; ``"annotated"`` is unchanged. Apply it after an oracle.

    Keyword Args:
        generator / seed: the RNG; its state is in :meth:`state_dict`.
        keys (PreferenceKeys, optional): the names of the segment roots and of ``explanation``,
            read and written. Default ``PreferenceKeys()``.
        explanation_key (NestedKey, optional): a shorthand that renames ``keys``'s ``explanation``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_annopref.teachers import RandomMarks
        >>> mask = torch.zeros(3, 10, dtype=torch.bool)
        >>> mask[:, :4] = True
        >>> queries = TensorDict({"segment_0": {"explanation": mask}, "segment_1": {"explanation": mask}}, [3])
        >>> RandomMarks(seed=0)(queries)["segment_0", "explanation"].sum(-1).tolist()  # as many, elsewhere
        [4, 4, 4]
    """

    def __init__(
        self,
        *,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        keys: PreferenceKeys | None = None,
        explanation_key: NestedKey | None = None,
    ):
        super().__init__()
        self.generator = make_generator(generator, seed)
        self.keys = resolve_keys(keys, explanation=explanation_key)
        self.in_keys = self.keys.segment_entries("explanation")
        self.out_keys = list(self.in_keys)

    def forward(self, queries: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            mask = queries.get(key)
            counts = mask.sum(-1, keepdim=True)
            # A step's rank in a random order; the `count` first steps are marked.
            order = torch.rand(mask.shape, generator=self.generator).argsort(-1)
            ranks = order.argsort(-1).to(mask.device)
            queries.set(key, ranks < counts)
        return queries

    def get_extra_state(self) -> dict:
        """The generator's state, in ``state_dict()`` under ``"_extra_state"``."""
        return {"rng_state": self.generator.get_state()}

    def set_extra_state(self, state: dict) -> None:
        self.generator.set_state(state["rng_state"])
