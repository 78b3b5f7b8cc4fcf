"""The one schema of the tensordict keys a query is made of (docs/keys.md)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from tensordict import NestedKey, TensorDictBase, unravel_key

__all__ = ["PreferenceKeys", "resolve_keys"]

_SEGMENT_FIELDS = ("segment_0", "segment_1")
_STEP_FIELDS = ("observation", "action", "env_reward", "explanation", "proposal")
_QUERY_FIELDS = ("annotated", "preference")


@dataclass(frozen=True)
class PreferenceKeys:
    """The names of the entries of a query TensorDict ``[N]``, defined once for every component.

    A query holds two segments, each under its root, with per-step entries inside, and
    per-query entries beside them:

    =================  ==========================================  =============================
    field              entry (default name)                        shape, meaning
    =================  ==========================================  =============================
    ``segment_0``      ``"segment_0"``                             root of the first segment
    ``segment_1``      ``"segment_1"``                             root of the second segment
    ``observation``    ``(segment_i, "observation")``              ``[N, T, obs]`` states
    ``action``         ``(segment_i, "action")``                   ``[N, T, act]`` actions
    ``env_reward``     ``(segment_i, "env_reward")``               ``[N, T]`` true reward
    ``explanation``    ``(segment_i, "explanation")``              ``[N, T]`` bool, marked steps
    ``proposal``       ``(segment_i, "proposal")``                 ``[N, T]`` bool, proposed marks
    ``annotated``      ``"annotated"``                             ``[N]`` bool, carries marks
    ``preference``     ``"preference"``                            ``[N]`` P(σ1 ≻ σ0)
    =================  ==========================================  =============================

    The defaults are the canonical names. Components that read or write queries take the
    schema as their ``keys`` argument (:class:`~torchrl_annopref.TrajectoryBuffer`,
    :class:`~torchrl_annopref.PreferenceBuffer`, :func:`~torchrl_annopref.sample_queries`,
    the teachers and oracles, :class:`~torchrl_annopref.human.QueryQueue`); the loss takes
    it too, and its :meth:`~torchrl_annopref.AnnotatedPreferenceLoss.set_keys` still renames
    one entry at a time. What is stored *on disk* (a PreferenceBuffer's folder and
    state_dict, the labelling queue's database) always uses the canonical names, whatever
    the schema: a store stays readable by a buffer with any schema, by older versions of
    the library, and by the labelling app, which does not know the trainer's schema.

    Every field is a :data:`~tensordict.NestedKey`; per-step fields are relative to the
    segment roots. The roots and per-query entries must be distinct, and so must the
    per-step entries, none inside another.

    Examples:
        >>> from torchrl_annopref import PreferenceKeys
        >>> keys = PreferenceKeys(observation="obs", action="act", env_reward="true_reward")
        >>> keys.segment_entries("observation")
        [('segment_0', 'obs'), ('segment_1', 'obs')]
        >>> keys.replace(segment_1=("pair", "right")).segment_entries("action")
        [('segment_0', 'act'), ('pair', 'right', 'act')]
        >>> PreferenceKeys(observation="action")
        Traceback (most recent call last):
          ...
        ValueError: PreferenceKeys: the per-step entries observation and action are both 'action' (or one is inside the other); give them distinct names.
    """

    segment_0: NestedKey = "segment_0"
    segment_1: NestedKey = "segment_1"
    observation: NestedKey = "observation"
    action: NestedKey = "action"
    env_reward: NestedKey = "env_reward"
    explanation: NestedKey = "explanation"
    annotated: NestedKey = "annotated"
    preference: NestedKey = "preference"
    proposal: NestedKey = "proposal"  # last: positional schemas of earlier versions keep their meaning

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            try:
                key = unravel_key(value)
            except Exception:  # noqa: BLE001 - tensordict's error does not name the field
                key = None
            if not key:
                raise TypeError(
                    f"PreferenceKeys.{field.name} must be a NestedKey (a string or tuple of strings), got {value!r}."
                )
            object.__setattr__(self, field.name, key)
        for group, fields in (
            ("roots and per-query entries", _SEGMENT_FIELDS + _QUERY_FIELDS),
            ("per-step entries", _STEP_FIELDS),
        ):
            for i, a in enumerate(fields):
                for b in fields[i + 1 :]:
                    ka, kb = _as_tuple(getattr(self, a)), _as_tuple(getattr(self, b))
                    if ka[: len(kb)] == kb or kb[: len(ka)] == ka:
                        raise ValueError(
                            f"PreferenceKeys: the {group} {a} and {b} are both {getattr(self, a)!r} "
                            "(or one is inside the other); give them distinct names."
                        )

    @property
    def segments(self) -> tuple[NestedKey, NestedKey]:
        """The two segment roots, ``(segment_0, segment_1)``."""
        return self.segment_0, self.segment_1

    def segment_entries(self, field: str) -> list[NestedKey]:
        """The entry of the per-step ``field`` (e.g. ``"observation"``) in each segment, segment_0 first."""
        if field not in _STEP_FIELDS:
            raise ValueError(f"{field!r} is not a per-step field of PreferenceKeys; choose one of {_STEP_FIELDS}.")
        return [unravel_key((root, getattr(self, field))) for root in self.segments]

    def replace(self, **fields) -> PreferenceKeys:
        """A copy with the given fields renamed, e.g. ``keys.replace(preference="label")``."""
        return dataclasses.replace(self, **fields)

    def check(self, td: TensorDictBase, required, owner: str) -> None:
        """Raises a ``KeyError`` naming the first entry of ``required`` that ``td`` lacks, and those it has."""
        present = td.keys(include_nested=True)
        for key in required:
            if key not in present:
                have = sorted(map(str, td.keys(include_nested=True, leaves_only=True)))
                raise KeyError(f"{owner} needs {key!r}; the queries have {have}.")

    def rename(self, td: TensorDictBase, to: PreferenceKeys) -> TensorDictBase:
        """``td`` with its entries named as in the schema ``to`` (a new TensorDict sharing the tensors).

        Entries under a segment root move to ``to``'s root (per-step fields renamed, any
        other entry, such as ``"physics"``, kept under its name); per-query fields are renamed;
        anything else is kept. ``td`` itself, when the two schemas are equal.
        """
        if to == self:
            return td
        out = td.empty()
        for key, value in td.items(include_nested=True, leaves_only=True):
            out.set(self._renamed_key(_as_tuple(key), to), value)
        return out

    def _renamed_key(self, key: tuple, to: PreferenceKeys) -> NestedKey:
        for field in _QUERY_FIELDS:
            own = _as_tuple(getattr(self, field))
            if key[: len(own)] == own:
                return unravel_key(_as_tuple(getattr(to, field)) + key[len(own) :])
        for field in _SEGMENT_FIELDS:
            root = _as_tuple(getattr(self, field))
            if key[: len(root)] == root:
                rest = key[len(root) :]
                for step in _STEP_FIELDS:
                    own = _as_tuple(getattr(self, step))
                    if rest[: len(own)] == own:
                        rest = _as_tuple(getattr(to, step)) + rest[len(own) :]
                        break
                return unravel_key(_as_tuple(getattr(to, field)) + rest)
        return unravel_key(key)


def resolve_keys(keys: PreferenceKeys | None, **fields: NestedKey | None) -> PreferenceKeys:
    """A component's schema: ``keys`` (checked; default ``PreferenceKeys()``) with the ``fields`` that are not
    ``None`` renamed, for single-key shorthands such as a teacher's ``reward_key``."""
    if keys is None:
        keys = PreferenceKeys()
    elif not isinstance(keys, PreferenceKeys):
        raise TypeError(f"keys must be a PreferenceKeys, got {type(keys).__name__}.")
    given = {name: value for name, value in fields.items() if value is not None}
    return keys.replace(**given) if given else keys


def _as_tuple(key: NestedKey) -> tuple:
    return key if isinstance(key, tuple) else (key,)
