"""PEBBLE's feedback round as a component any TorchRL loop can drive."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDictBase, unravel_key
from torch import nn
from torchrl.data import ReplayBuffer
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_annopref._utils import check_int, check_number, make_generator
from torchrl_annopref.data import PreferenceBuffer, PreferenceKeys, TrajectoryBuffer
from torchrl_annopref.objectives import AnnotatedPreferenceLoss
from torchrl_annopref.queries import SELECTION_METHODS, sample_queries
from torchrl_annopref.reward import RewardModelEnsemble, RewardModelTransform
from torchrl_annopref.teachers import ScriptedTeacher
from torchrl_annopref.training import MAX_EPOCHS, make_reward_optimizer, train_reward_model

__all__ = ["PreferenceFeedback"]

EVENTS = ("labelled", "round_end")
_STATE_VERSION = 2  # 2: the teacher's and the oracle's state_dict (1: ScriptedTeacher.state(), oracle generators)


class PreferenceFeedback(TrainerHookBase):
    """Feedback rounds of (annotated) PEBBLE, driven by the batches of any TorchRL loop.

    Hand it every collector batch with :meth:`extend` (or call it: ``feedback(batch)``
    extends and runs a round when one is due). Batches may have any batch shape a
    collector yields: ``[T]`` for one env, ``[num_envs, T]`` for batched envs (time
    last), with partial resets and episodes cut across batches; they go into
    ``query_pool``, and their frames are counted. Padded batches (a collector's
    ``split_trajs`` or ``trajs_per_batch``, with a ``("collector", "mask")`` holding
    False) are refused: the pool needs every step. Batches are held as handed
    over and moved into the pool in one concatenation when it is next read (a
    round, :meth:`state_dict`, ``feedback.query_pool``), which costs far less than
    one pool update per batch of one step; a collector built with
    ``return_same_td=True`` hands the same TensorDict every time, which is refused:
    pass ``batch.clone()``.

    A round is due once ``start_frames`` frames are collected (PEBBLE: after the
    seed and state-entropy pre-training steps), then ``every`` frames after the
    previous round, until ``max_queries`` queries have been asked. A round
    (:meth:`run_round`):

    1. draws ``per_round`` queries from the pool: ``first_selection`` in the first
       round (the ensemble knows nothing yet), ``selection`` after
       (see :func:`~torchrl_annopref.sample_queries`);
    2. labels them with ``teacher`` (its skip/equal thresholds updated first from the
       pool's last 10 finished episodes, as B-Pref does) and, if given, marks steps
       with ``oracle``;
    3. stores them in the durable ``preference_buffer`` (a teacher whose ``buffer``
       is this preference buffer, such as a
       :class:`~torchrl_annopref.human.HumanTeacher`, stores them itself);
    4. trains the reward model with :func:`~torchrl_annopref.train_reward_model`;
    5. relabels ``replay_buffer`` in place with the new reward model.

    Labels stored by a run that died after step 3 and before its state was saved are
    used by the resumed run's next round instead of being asked again (a scripted
    teacher's round is drawn again and dropped, so every random stream goes on as in
    an uninterrupted run). A teacher that stores its labels itself (its ``buffer`` is
    ``preference_buffer``) is asked in every round, with ``teacher.label_round(queries,
    round_index)`` where it has one: the human teacher then takes up the queries of a
    round that a dead run published, with their answers, instead of publishing more
    (docs/human.md). When training ends, :meth:`finish` tells such a teacher the run
    wants no more labels. Callbacks
    registered for ``"labelled"`` run after step 3, those for ``"round_end"`` after
    step 5; each is called as ``fn(feedback, metrics)`` (PEBBLE resets the critic at
    the end of the first round that trains the reward: ``feedback.reward_updates == 1``).
    Labels already in ``preference_buffer`` when the component is built are earlier
    labels: trained on from the first round, not counted as queries of this run.

    Devices: the reward model computes where ``loss.reward_model``'s parameters are, and
    everything it reads is moved there: segments scored for selection, minibatches of
    reward training, replay-buffer chunks being relabelled (the rewards go back to the
    storage's device). The query pool, the preference buffer and the replay buffer may
    so stay on the CPU whatever device the model and the collector use
    (``TrajectoryBuffer(device="cpu")`` keeps GPU collector batches out of GPU memory;
    ``PreferenceBuffer(device=model_device)`` hands the trainer batches already there).
    The random generators are CPU generators (docs/device.md).

    Keys: queries are named by the query pool's schema, ``query_pool.keys``
    (:class:`~torchrl_annopref.PreferenceKeys`); the loss, the preference buffer, the
    teacher and the oracle must use the same one (each ``keys=``), which is checked here:
    a component with another schema is refused by name. The default reward transform
    reads the transitions' observation and action where the pool does (docs/keys.md).

    Args:
        query_pool: the recent episodes queries are drawn from.
        loss: the reward loss; its ``reward_model`` is the ensemble trained and used
            for selection and relabelling.
        preference_buffer: where labels are stored.
        teacher: labels queries: a :class:`~torchrl_annopref.ScriptedTeacher`, a
            :class:`~torchrl_annopref.human.HumanTeacher`, or any callable
            ``queries -> labelled queries``.

    Keyword Args:
        oracle: marks steps of labelled queries (e.g.
            :class:`~torchrl_annopref.GroundTruthOracle`); ``None``: preferences only.
        optimizer: of the reward model. Default: :func:`~torchrl_annopref.make_reward_optimizer`.
        replay_buffer: relabelled after each reward update (any TorchRL storage
            :meth:`~torchrl_annopref.RewardModelTransform.relabel_replay_buffer` accepts).
        reward_transform: the transform that relabels; default one over ``loss.reward_model``
            reading ``query_pool.observation_key`` and ``query_pool.action_key``.
        start_frames (int): frames before the first round. Default 0.
        every (int): frames between rounds. Default 20,000 (the paper).
        max_queries (int): queries asked in all (B-Pref's total feedback). Default 700.
        per_round (int): queries per round. Default 70.
        selection / first_selection (str): query selection methods. Defaults
            ``"disagreement"`` / ``"uniform"``.
        large_batch (int): candidates scored per query kept. Default 10 (B-Pref).
        max_episode_steps (int, optional): the env's episode length, for the teacher's
            thresholds; default: the longest episode in the pool.
        batch_size, max_epochs, target_accuracy: of :func:`~torchrl_annopref.train_reward_model`.
            Defaults 32, 50, 0.97.
        generator (torch.Generator, optional) / seed (int, optional): the minibatch order
            of reward training.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_annopref import (AnnotatedPreferenceLoss, GroundTruthOracle, PreferenceBuffer,
        ...     PreferenceFeedback, RewardModelEnsemble, ScriptedTeacher, TrajectoryBuffer)
        >>> ensemble = RewardModelEnsemble(3, 1, num_cells=16, depth=1, seed=0)
        >>> feedback = PreferenceFeedback(
        ...     TrajectoryBuffer(20, segment_length=10, seed=0),
        ...     AnnotatedPreferenceLoss(ensemble, explanation="contribution"),
        ...     PreferenceBuffer(40), ScriptedTeacher.from_preset("oracle", seed=0),
        ...     oracle=GroundTruthOracle(seed=0), every=100, max_queries=40, per_round=20, seed=0)
        >>> def batch(t):  # 50 steps of one env, an episode ending every 25 steps
        ...     done = (torch.arange(t, t + 50) % 25 == 24).unsqueeze(-1)
        ...     return TensorDict({"observation": torch.randn(50, 3), "action": torch.rand(50, 1),
        ...         "next": {"reward": torch.randn(50, 1), "done": done}}, [50])
        >>> metrics = [feedback(batch(t)) for t in range(0, 300, 50)]
        >>> [m["feedback/labels"] for m in metrics if m is not None]
        [20, 40]
    """

    def __init__(
        self,
        query_pool: TrajectoryBuffer,
        loss: AnnotatedPreferenceLoss,
        preference_buffer: PreferenceBuffer,
        teacher: Callable[[TensorDictBase], TensorDictBase],
        *,
        oracle: Callable[[TensorDictBase], TensorDictBase] | None = None,
        optimizer: torch.optim.Optimizer | None = None,
        replay_buffer: ReplayBuffer | None = None,
        reward_transform: RewardModelTransform | None = None,
        start_frames: int = 0,
        every: int = 20_000,
        max_queries: int = 700,
        per_round: int = 70,
        selection: str = "disagreement",
        first_selection: str = "uniform",
        large_batch: int = 10,
        max_episode_steps: int | None = None,
        batch_size: int = 32,
        max_epochs: int = MAX_EPOCHS,
        target_accuracy: float = 0.97,
        generator: torch.Generator | None = None,
        seed: int | None = None,
    ):
        for name, value in (
            ("every", every),
            ("max_queries", max_queries),
            ("per_round", per_round),
            ("large_batch", large_batch),
            ("batch_size", batch_size),
            ("max_epochs", max_epochs),
        ):
            check_int(name, value)
        check_int("start_frames", start_frames, low=0)
        if max_episode_steps is not None:
            check_int("max_episode_steps", max_episode_steps)
        for name, method in (("selection", selection), ("first_selection", first_selection)):
            if method not in SELECTION_METHODS:
                raise ValueError(f"{name} must be one of {SELECTION_METHODS}, got {method!r}.")
        check_number("target_accuracy", target_accuracy, 0, 1, low_open=True)
        _check_same_keys(query_pool, loss, preference_buffer, teacher, oracle)
        self._query_pool = query_pool
        self._pending: list[TensorDictBase] = []  # batches not moved into the pool yet
        self.loss, self.preference_buffer = loss, preference_buffer
        self.teacher: Any = teacher  # any callable; its state is saved where it has one
        self.oracle: Any = oracle
        self.optimizer = make_reward_optimizer(loss) if optimizer is None else optimizer
        self.replay_buffer = replay_buffer
        if reward_transform is None:
            reward_transform = RewardModelTransform(
                loss.reward_model, observation_key=query_pool.observation_key, action_key=query_pool.action_key
            )
        self.reward_transform = reward_transform
        self.every, self.max_queries, self.per_round = every, max_queries, per_round
        self.selection, self.first_selection, self.large_batch = selection, first_selection, large_batch
        self.max_episode_steps = max_episode_steps
        self.train_options: dict[str, Any] = {
            "batch_size": batch_size,
            "max_epochs": max_epochs,
            "target_accuracy": target_accuracy,
        }
        self.generator = make_generator(generator, seed)
        self.callbacks: dict[str, list[Callable]] = {event: [] for event in EVENTS}
        # Counters, all in state_dict.
        self.frames = 0
        self.next_round = start_frames
        self.rounds = 0
        self.queries_asked = 0
        self.reward_updates = 0  # rounds that trained the reward model
        # Labels already stored are earlier data, trained on, not queries of this run; after load_state_dict, labels
        # stored beyond the saved count are those of a round that died before its state was saved.
        self.labels_counted = len(preference_buffer)

    # -- what a loop calls ---------------------------------------------------------
    @property
    def reward_model(self) -> RewardModelEnsemble:
        return self.loss.reward_model

    @property
    def query_pool(self) -> TrajectoryBuffer:
        """The query pool, with every batch handed over so far."""
        self._move_pending()
        return self._query_pool

    def _move_pending(self) -> None:
        if self._pending:
            self._query_pool.extend(torch.cat(self._pending, dim=-1))  # time is the last batch dim
            self._pending = []

    @property
    def done(self) -> bool:
        """Every query of the budget has been asked."""
        return self.queries_asked >= self.max_queries

    @property
    def round_due(self) -> bool:
        return not self.done and self.frames >= self.next_round

    def extend(self, batch: TensorDictBase) -> None:
        """Adds a collector batch (``[T]`` or ``[num_envs, T]``) to the query pool and counts its frames."""
        if self._pending and batch is self._pending[-1]:
            raise ValueError(
                "PreferenceFeedback.extend got the same TensorDict twice (a collector with "
                "return_same_td=True?): pass batch.clone()."
            )
        mask = batch.get(("collector", "mask"), None)
        if mask is not None and not bool(mask.all()):
            raise ValueError(
                "PreferenceFeedback takes unpadded batches: this one has a ('collector', 'mask') with "
                "padding (split_trajs or trajs_per_batch); build the collector without them."
            )
        if not len(self._query_pool) or (self._pending and batch.batch_size[:-1] != self._pending[-1].batch_size[:-1]):
            # The first batch, or another number of envs: straight into the pool, which refuses a bad one by name.
            self._move_pending()
            self._query_pool.extend(batch)
        else:
            self._pending.append(batch)
            if len(self._pending) >= 1024:  # bounds the concatenation's cost and what is held
                self._move_pending()
        self.frames += batch.batch_size.numel()  # not batch.numel(): a TensorDict's is at least 1

    def __call__(self, batch: TensorDictBase) -> dict[str, float] | None:
        """:meth:`extend`, then :meth:`run_round` if one is due; returns its metrics, else ``None``."""
        self.extend(batch)
        return self.run_round() if self.round_due else None

    def register_callback(self, event: str, fn: Callable[[PreferenceFeedback, dict], None]) -> None:
        """Calls ``fn(feedback, metrics)`` at ``event``: ``"labelled"`` or ``"round_end"``."""
        if event not in EVENTS:
            raise ValueError(f"event must be one of {EVENTS}, got {event!r}.")
        self.callbacks[event].append(fn)

    def register(self, trainer: Trainer, name: str = "preference_feedback") -> None:
        """Runs in a TorchRL :class:`~torchrl.trainers.Trainer` on every collected batch.

        Registered at ``"pre_steps_log"``: after ``"batch_process"`` (where
        :class:`~torchrl.trainers.ReplayBufferTrainer` extends the replay buffer), before
        the optimisation steps; a round's metrics go to the trainer's logger. Saved and
        loaded with the trainer's own checkpoints.
        """
        trainer.register_module(name, self)
        trainer.register_op("pre_steps_log", self)

    # -- the round -----------------------------------------------------------------
    def run_round(self) -> dict[str, float]:
        """One feedback round now, due or not; returns its metrics (``feedback/*``, ``reward/*``)."""
        if self.done:
            raise RuntimeError(
                f"the feedback budget is spent: {self.queries_asked} of {self.max_queries} queries asked."
            )
        asked = min(self.per_round, self.max_queries - self.queries_asked)
        stores_itself = getattr(self.teacher, "buffer", None) is self.preference_buffer
        if stores_itself:
            # Asked whatever the buffer holds: a teacher with label_round takes up the queries of a round a dead
            # run published and stores each answer once; the labels that run stored are kept, not asked again.
            self._label(asked)
        elif len(self.preference_buffer) == self.labels_counted:
            labelled = self._label(asked)
            assert labelled is not None  # None only with simulated_only
            if len(labelled):
                self.preference_buffer.extend(labelled)
        else:
            # A run stored this round's labels and died: they are used, not asked again, and the round's draws
            # are made again and dropped, so the streams go on as the dead run's did (else the next round repeats
            # this round's draws and asks some of its queries twice). Only a scripted teacher labels again.
            self._label(asked, simulated_only=True)
        self.queries_asked += asked
        self.labels_counted = len(self.preference_buffer)
        self.rounds += 1
        self.next_round = self.frames + self.every
        metrics: dict[str, float] = {
            "feedback/labels": self.labels_counted,
            "feedback/queries": self.queries_asked,
            "feedback/annotated": self.preference_buffer.num_annotated,
            "feedback/rounds": self.rounds,
        }
        self._run_callbacks("labelled", metrics)
        if len(self.preference_buffer):  # a human teacher may not have answered yet
            history = train_reward_model(
                self.loss, self.preference_buffer, self.optimizer, generator=self.generator, **self.train_options
            )
            metrics.update({f"reward/{k}": v for k, v in history[-1].items()})
            self.reward_updates += 1
            if self.replay_buffer is not None:
                self.reward_transform.relabel_replay_buffer(self.replay_buffer)
        self._run_callbacks("round_end", metrics)
        return metrics

    def _label(self, num_queries: int, simulated_only: bool = False) -> TensorDictBase | None:
        """Draws ``num_queries`` queries, labels and marks them; ``simulated_only``: draws them, and labels
        and marks them only with a :class:`~torchrl_annopref.ScriptedTeacher` (returns None otherwise)."""
        if hasattr(self.teacher, "update_thresholds") and self.query_pool.episode_returns().numel():
            episode_steps = self.max_episode_steps or max(len(ep) for ep in self.query_pool.episodes())
            self.teacher.update_thresholds(
                self.query_pool.mean_episode_return(last=10), self.query_pool.segment_length, episode_steps
            )
        method = self.first_selection if self.rounds == 0 else self.selection
        queries = sample_queries(self.query_pool, self.reward_model, num_queries, method, large_batch=self.large_batch)
        if simulated_only and not isinstance(self.teacher, ScriptedTeacher):
            return None
        if hasattr(self.teacher, "label_round"):  # a round is published once, whatever crashes and resumes
            labelled = self.teacher.label_round(queries, self.rounds)
        else:
            labelled = self.teacher(queries)
        return labelled if self.oracle is None or not len(labelled) else self.oracle(labelled)

    def finish(self) -> int:
        """The run wants no more labels. A teacher with ``finish`` (the
        :class:`~torchrl_annopref.human.HumanTeacher`) stores the answers that arrived since
        the last round (kept as extra labels, not trained on) and withdraws the queries still
        unanswered, so the labelling app offers them no more. Returns how many labels it stored.
        A loop calls it once its training ends; calling it again is harmless.
        """
        before = len(self.preference_buffer)
        if hasattr(self.teacher, "finish"):
            self.teacher.finish()
        self.labels_counted = len(self.preference_buffer)
        return self.labels_counted - before

    def _run_callbacks(self, event: str, metrics: dict) -> None:
        for fn in self.callbacks[event]:
            fn(self, metrics)

    # -- checkpointing ---------------------------------------------------------------
    def state_dict(self) -> dict:
        """Counters, the query pool, the reward model and its optimiser, the reward transform's
        standardisation statistics, the loss's random generators and the ``state_dict()`` of the
        teacher and of the oracle (their generators and thresholds; ``None`` for one without). The
        labels themselves live in the durable preference buffer."""
        return {
            "version": _STATE_VERSION,
            "frames": self.frames,
            "next_round": self.next_round,
            "rounds": self.rounds,
            "queries_asked": self.queries_asked,
            "labels_counted": self.labels_counted,
            "reward_updates": self.reward_updates,
            "generator": self.generator.get_state(),
            "query_pool": self.query_pool.state_dict(),
            "reward_model": self.reward_model.state_dict(),
            "reward_standardization": _own_buffers(self.reward_transform),
            "optimizer": self.optimizer.state_dict(),
            # The loss keeps its generator as a plain attribute, outside its own state_dict.
            "loss_generators": [g.get_state() for g in _generators(self.loss)],
            "teacher": self.teacher.state_dict() if hasattr(self.teacher, "state_dict") else None,
            "oracle": self.oracle.state_dict() if hasattr(self.oracle, "state_dict") else None,
        }

    def load_state_dict(self, state_dict: dict) -> None:
        """Restores :meth:`state_dict`; a later round then draws what the saved run would have.

        Also reads the state of version 1 (before the teacher and the oracle had ``state_dict``).
        """
        version = state_dict.get("version", 1)
        if version not in (1, _STATE_VERSION):
            raise ValueError(
                f"this PreferenceFeedback state has version {version}; this version of "
                f"torchrl-annopref reads versions 1 and {_STATE_VERSION}."
            )
        if state_dict["labels_counted"] > len(self.preference_buffer):
            raise ValueError(
                f"this state counted {state_dict['labels_counted']} stored labels but the preference buffer holds "
                f"{len(self.preference_buffer)}: it belongs to another preference buffer."
            )
        for key in ("frames", "next_round", "rounds", "queries_asked", "labels_counted", "reward_updates"):
            setattr(self, key, state_dict[key])
        self.generator.set_state(state_dict["generator"])
        self._pending = []  # batches of the run before the load
        self._query_pool.load_state_dict(state_dict["query_pool"])
        self.reward_model.load_state_dict(state_dict["reward_model"])
        for name, value in state_dict["reward_standardization"].items():
            getattr(self.reward_transform, name).copy_(value)  # in place: the transform's clones share them
        self.optimizer.load_state_dict(state_dict["optimizer"])
        _set_states("loss", _generators(self.loss), state_dict["loss_generators"])
        if hasattr(self.teacher, "load_state_dict"):
            saved = state_dict["teacher"]
            # Version 1 held ScriptedTeacher.state(), the extra state of its state_dict now.
            self.teacher.load_state_dict({"_extra_state": saved} if version == 1 else saved)
        if version == 1:  # the oracle's generators, in module order
            _set_states("oracle", _generators(self.oracle), state_dict["oracle_generators"])
        elif hasattr(self.oracle, "load_state_dict"):
            self.oracle.load_state_dict(state_dict["oracle"])

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(frames={self.frames}, rounds={self.rounds}, queries_asked={self.queries_asked}"
            f"/{self.max_queries}, labels={self.labels_counted}, next_round={self.next_round})"
        )


def _check_same_keys(query_pool, loss, preference_buffer, teacher, oracle) -> None:
    """Refuses a component whose :class:`PreferenceKeys` differ from the query pool's, naming it and the field."""
    keys = query_pool.keys
    named = [("the loss", {name: getattr(loss.tensor_keys, name) for name in loss._AcceptedKeys.__dataclass_fields__})]
    parts = [("the preference buffer", preference_buffer), ("the teacher", teacher)]
    parts += [("the oracle", m) for m in (oracle.modules() if isinstance(oracle, nn.Module) else [oracle])]
    named += [(who, vars(part.keys)) for who, part in parts if isinstance(getattr(part, "keys", None), PreferenceKeys)]
    for who, fields in named:
        differ = {
            name: (value, getattr(keys, name))
            for name, value in fields.items()
            if unravel_key(value) != getattr(keys, name)
        }
        if differ:
            raise ValueError(
                f"{who} names the query entries differently from the query pool (theirs, the pool's): "
                f"{differ}; build every component with the same keys=PreferenceKeys(...)."
            )


def _own_buffers(module: nn.Module) -> dict[str, torch.Tensor]:
    """``module``'s buffers, without its submodules' (the transform's, not its ensemble's)."""
    return {name: buffer.clone() for name, buffer in module.named_buffers(recurse=False)}


def _set_states(part: str, generators: list[torch.Generator], states: list[torch.Tensor]) -> None:
    if len(generators) != len(states):
        raise ValueError(f"the saved {part} had {len(states)} random generator(s), this one has {len(generators)}.")
    for generator, saved in zip(generators, states):
        generator.set_state(saved)


def _generators(module) -> list[torch.Generator]:
    """The random generators held by ``module`` and its submodules, in module order."""
    if not isinstance(module, nn.Module):
        return []
    found = [getattr(m, "generator", None) for m in module.modules()]
    return [g for g in found if isinstance(g, torch.Generator)]
