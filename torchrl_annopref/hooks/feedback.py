"""PEBBLE's feedback round as a component any TorchRL loop can drive: the facade over the round's parts."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDictBase, unravel_key
from torch import nn
from torchrl.data import ReplayBuffer
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_annopref._compat import accepted_key_names
from torchrl_annopref.data import PreferenceBuffer, PreferenceKeys, TrajectoryBuffer
from torchrl_annopref.hooks.labelling import LabellingStep
from torchrl_annopref.hooks.relabelling import ReplayRelabeller
from torchrl_annopref.hooks.reward_trainer import RewardTrainer
from torchrl_annopref.hooks.schedule import FeedbackSchedule
from torchrl_annopref.objectives import AnnotatedPreferenceLoss
from torchrl_annopref.reward import RewardModelEnsemble, RewardModelTransform
from torchrl_annopref.training import MAX_EPOCHS

__all__ = ["PreferenceFeedback"]

EVENTS = ("labelled", "round_end")
# 3: one state_dict per part; 2: one flat dict (read); 1: before the teacher's and the oracle's state_dict (refused).
_STATE_VERSION = 3


def _part_attribute(part: str, name: str, doc: str) -> Any:
    """An attribute of the facade that is ``name`` of its part ``part``, read and written there."""

    def get(self):
        return getattr(getattr(self, part), name)

    def set_(self, value) -> None:
        setattr(getattr(self, part), name, value)

    return property(get, set_, doc=doc)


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
    (:meth:`run_round`) runs the round's parts, each public with its own
    ``state_dict`` (and held here as ``schedule``, ``labelling``, ``trainer`` and
    ``relabelling``):

    1. :class:`~torchrl_annopref.hooks.FeedbackSchedule` says the round is due and how
       many queries it asks (``per_round``, the last round what is left);
    2. :class:`~torchrl_annopref.hooks.LabellingStep` draws them from the pool
       (``first_selection`` in the first round, when the ensemble knows nothing yet,
       ``selection`` after; see :func:`~torchrl_annopref.sample_queries`), has
       ``teacher`` label them (its skip/equal thresholds updated first from the pool's
       last 10 finished episodes, as B-Pref does) and, if given, ``oracle`` mark steps,
       and stores them in the durable ``preference_buffer`` (a teacher whose ``buffer``
       is this preference buffer, such as a :class:`~torchrl_annopref.human.HumanTeacher`,
       stores them itself);
    3. :class:`~torchrl_annopref.hooks.RewardTrainer` trains the reward model with
       :func:`~torchrl_annopref.train_reward_model` (``batch_size``, ``max_epochs``,
       ``target_accuracy``);
    4. :class:`~torchrl_annopref.hooks.ReplayRelabeller` relabels ``replay_buffer`` in
       place with the new reward model.

    :meth:`from_parts` composes parts built otherwise (another training rule, say).
    Labels stored by a run that died after step 2 and before its state was saved are
    used by the resumed run's next round instead of being asked again (a scripted
    teacher's round is drawn again and dropped, so every random stream goes on as in
    an uninterrupted run). A teacher that stores its labels itself (its ``buffer`` is
    ``preference_buffer``) is asked in every round, with ``teacher.label_round(queries,
    round_index)`` where it has one: the human teacher then takes up the queries of a
    round that a dead run published, with their answers, instead of publishing more
    (docs/human.md). When training ends, :meth:`finish` tells such a teacher the run
    wants no more labels. Callbacks
    registered for ``"labelled"`` run after step 2, those for ``"round_end"`` after
    step 4; each is called as ``fn(feedback, metrics)`` (PEBBLE resets the critic at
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
            Defaults 32, 50, 0.97 (``None``: every round runs ``max_epochs`` epochs).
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
        target_accuracy: float | None = 0.97,
        generator: torch.Generator | None = None,
        seed: int | None = None,
    ):
        schedule = FeedbackSchedule(
            start_frames=start_frames, every=every, max_queries=max_queries, per_round=per_round
        )
        labelling = LabellingStep(
            query_pool,
            loss.reward_model,
            teacher,
            preference_buffer,
            oracle=oracle,
            selection=selection,
            first_selection=first_selection,
            large_batch=large_batch,
            max_episode_steps=max_episode_steps,
        )
        trainer = RewardTrainer(
            loss,
            optimizer,
            batch_size=batch_size,
            max_epochs=max_epochs,
            target_accuracy=target_accuracy,
            generator=generator,
            seed=seed,
        )
        if reward_transform is None:
            reward_transform = RewardModelTransform(
                loss.reward_model, observation_key=query_pool.observation_key, action_key=query_pool.action_key
            )
        self._compose(schedule, labelling, trainer, ReplayRelabeller(reward_transform, replay_buffer))

    @classmethod
    def from_parts(
        cls,
        schedule: FeedbackSchedule,
        labelling: LabellingStep,
        trainer: RewardTrainer,
        relabelling: ReplayRelabeller,
    ) -> PreferenceFeedback:
        """The component over parts built by hand: ``labelling`` must select with the model ``trainer`` trains.

        Examples:
            >>> from torchrl_annopref import (AnnotatedPreferenceLoss, PreferenceBuffer, PreferenceFeedback,
            ...     RewardModelEnsemble, RewardModelTransform, ScriptedTeacher, TrajectoryBuffer)
            >>> from torchrl_annopref.hooks import FeedbackSchedule, LabellingStep, ReplayRelabeller, RewardTrainer
            >>> ensemble = RewardModelEnsemble(3, 1, num_cells=8, depth=1, seed=0)
            >>> feedback = PreferenceFeedback.from_parts(
            ...     FeedbackSchedule(every=100, max_queries=40, per_round=20),
            ...     LabellingStep(TrajectoryBuffer(20, segment_length=10, seed=0), ensemble,
            ...                   ScriptedTeacher.from_preset("oracle", seed=0), PreferenceBuffer(40)),
            ...     RewardTrainer(AnnotatedPreferenceLoss(ensemble), updates_per_round=20, seed=0),
            ...     ReplayRelabeller(RewardModelTransform(ensemble)))
            >>> feedback.trainer.epochs(64)  # 2 minibatches of 32 an epoch
            10
        """
        feedback = cls.__new__(cls)
        feedback._compose(schedule, labelling, trainer, relabelling)
        return feedback

    def _compose(self, schedule, labelling, trainer, relabelling) -> None:
        if labelling.reward_model is not trainer.loss.reward_model:
            raise ValueError(
                "the labelling step selects queries with another reward model than the trainer trains: build "
                "LabellingStep with the trainer's loss.reward_model."
            )
        _check_same_keys(
            labelling.query_pool, trainer.loss, labelling.preference_buffer, labelling.teacher, labelling.oracle
        )
        self.schedule: FeedbackSchedule = schedule
        self.labelling: LabellingStep = labelling
        self.trainer: RewardTrainer = trainer
        self.relabelling: ReplayRelabeller = relabelling
        self._pending: list[TensorDictBase] = []  # batches not moved into the pool yet
        self.callbacks: dict[str, list[Callable]] = {event: [] for event in EVENTS}

    # The parts' settings and counters, read and written where they live.
    frames = _part_attribute("schedule", "frames", "Frames collected.")
    next_round = _part_attribute("schedule", "next_round", "The frame count at which the next round is due.")
    rounds = _part_attribute("schedule", "rounds", "Rounds run.")
    queries_asked = _part_attribute("schedule", "queries_asked", "Queries asked so far.")
    every = _part_attribute("schedule", "every", "Frames between rounds.")
    max_queries = _part_attribute("schedule", "max_queries", "Queries asked in all.")
    per_round = _part_attribute("schedule", "per_round", "Queries per round.")
    preference_buffer = _part_attribute("labelling", "preference_buffer", "Where labels are stored.")
    teacher = _part_attribute("labelling", "teacher", "Labels the queries.")
    oracle = _part_attribute("labelling", "oracle", "Marks steps of the labelled queries, or None.")
    labels_counted = _part_attribute("labelling", "labels_counted", "The labels stored after the last round.")
    selection = _part_attribute("labelling", "selection", "The query selection after the first round.")
    first_selection = _part_attribute("labelling", "first_selection", "The first round's query selection.")
    large_batch = _part_attribute("labelling", "large_batch", "Candidates scored per query kept.")
    max_episode_steps = _part_attribute("labelling", "max_episode_steps", "The episode length for the thresholds.")
    loss = _part_attribute("trainer", "loss", "The reward loss.")
    optimizer = _part_attribute("trainer", "optimizer", "The reward model's optimiser.")
    generator = _part_attribute("trainer", "generator", "The minibatch order's generator.")
    reward_updates = _part_attribute("trainer", "rounds_trained", "Rounds that trained the reward model.")
    replay_buffer = _part_attribute("relabelling", "replay_buffer", "Relabelled after each reward update, or None.")
    reward_transform = _part_attribute("relabelling", "reward_transform", "The transform that relabels.")

    # -- what a loop calls ---------------------------------------------------------
    @property
    def reward_model(self) -> RewardModelEnsemble:
        return self.trainer.loss.reward_model

    @property
    def query_pool(self) -> TrajectoryBuffer:
        """The query pool, with every batch handed over so far."""
        self._move_pending()
        return self.labelling.query_pool

    def _move_pending(self) -> None:
        if self._pending:
            self.labelling.query_pool.extend(torch.cat(self._pending, dim=-1))  # time is the last batch dim
            self._pending = []

    @property
    def done(self) -> bool:
        """Every query of the budget has been asked."""
        return self.schedule.done

    @property
    def round_due(self) -> bool:
        return self.schedule.due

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
        pool = self.labelling.query_pool
        if not len(pool) or (self._pending and batch.batch_size[:-1] != self._pending[-1].batch_size[:-1]):
            # The first batch, or another number of envs: straight into the pool, which refuses a bad one by name.
            self._move_pending()
            pool.extend(batch)
        else:
            self._pending.append(batch)
            if len(self._pending) >= 1024:  # bounds the concatenation's cost and what is held
                self._move_pending()
        self.schedule.count(batch.batch_size.numel())  # not batch.numel(): a TensorDict's is at least 1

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
        asked = self.schedule.round_size()  # refuses a spent budget
        self._move_pending()
        self.labelling(asked, self.schedule.rounds)
        self.schedule.round_ran(asked)
        metrics: dict[str, float] = {
            "feedback/labels": self.labels_counted,
            "feedback/queries": self.queries_asked,
            "feedback/annotated": self.preference_buffer.num_annotated,
            "feedback/rounds": self.rounds,
        }
        self._run_callbacks("labelled", metrics)
        if len(self.preference_buffer):  # a human teacher may not have answered yet
            history = self.trainer(self.preference_buffer)
            metrics.update({f"reward/{k}": v for k, v in history[-1].items()})
            self.relabelling()
        self._run_callbacks("round_end", metrics)
        return metrics

    def finish(self) -> int:
        """The run wants no more labels. A teacher with ``finish`` (the
        :class:`~torchrl_annopref.human.HumanTeacher`) stores the answers that arrived since
        the last round (kept as extra labels, not trained on) and withdraws the queries still
        unanswered, so the labelling app offers them no more. Returns how many labels it stored.
        A loop calls it once its training ends; calling it again is harmless.
        """
        return self.labelling.finish()

    def _run_callbacks(self, event: str, metrics: dict) -> None:
        for fn in self.callbacks[event]:
            fn(self, metrics)

    # -- checkpointing ---------------------------------------------------------------
    def state_dict(self) -> dict:
        """Each part's ``state_dict()`` and the query pool's, with the format's ``"version"`` (3):
        ``"schedule"`` (the counters), ``"query_pool"``, ``"labelling"`` (the stored labels' count,
        the teacher's and the oracle's state), ``"trainer"`` (the reward model, its optimiser, the
        generators of the minibatch order and of the loss) and ``"relabelling"`` (the reward
        transform's standardisation statistics). The labels themselves live in the durable
        preference buffer."""
        return {
            "version": _STATE_VERSION,
            "schedule": self.schedule.state_dict(),
            "query_pool": self.query_pool.state_dict(),
            "labelling": self.labelling.state_dict(),
            "trainer": self.trainer.state_dict(),
            "relabelling": self.relabelling.state_dict(),
        }

    def load_state_dict(self, state_dict: dict) -> None:
        """Restores :meth:`state_dict`; a later round then draws what the saved run would have.

        Also reads the state of version 2 (one flat dict, before the round had parts); refuses
        version 1's (before the teacher and the oracle had ``state_dict``).
        """
        version = state_dict.get("version", 1)
        if version == 2:
            state_dict = _from_version_2(state_dict)
        elif version != _STATE_VERSION:
            written = " (written before the teacher and the oracle had a state_dict)" if version == 1 else ""
            raise ValueError(
                f"this PreferenceFeedback state has version {version}{written}; this version of "
                f"torchrl-annopref reads versions 2 and {_STATE_VERSION}: resume the run with the "
                "torchrl-annopref that wrote it."
            )
        self.labelling.check_state_dict(state_dict["labelling"])  # before anything changes
        self.trainer.load_state_dict(state_dict["trainer"])  # checks the loss's generator before it changes
        self.schedule.load_state_dict(state_dict["schedule"])
        self._pending = []  # batches of the run before the load
        self.labelling.query_pool.load_state_dict(state_dict["query_pool"])
        self.relabelling.load_state_dict(state_dict["relabelling"])
        self.labelling.load_state_dict(state_dict["labelling"])

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(frames={self.frames}, rounds={self.rounds}, queries_asked={self.queries_asked}"
            f"/{self.max_queries}, labels={self.labels_counted}, next_round={self.next_round})"
        )


def _from_version_2(state: dict) -> dict:
    """A state of version 2 (one flat dict over the round's objects) as version 3's, one entry per part."""
    loss_generators = state["loss_generators"]  # the generators found in the loss's modules: the loss's own
    if len(loss_generators) > 1:
        raise ValueError(
            f"this version 2 state holds {len(loss_generators)} generators of the loss; version 3 keeps one, "
            "loss.generator: resume the run with the torchrl-annopref that wrote it."
        )
    return {
        "version": 3,
        "schedule": {key: state[key] for key in ("frames", "next_round", "rounds", "queries_asked")},
        "query_pool": state["query_pool"],
        "labelling": {
            "labels_counted": state["labels_counted"],
            "teacher": state["teacher"],
            "oracle": state["oracle"],
        },
        "trainer": {
            "rounds_trained": state["reward_updates"],
            "generator": state["generator"],
            "reward_model": state["reward_model"],
            "optimizer": state["optimizer"],
            "loss_generator": loss_generators[0] if loss_generators else None,
        },
        "relabelling": {"standardization": state["reward_standardization"]},
    }


def _check_same_keys(query_pool, loss, preference_buffer, teacher, oracle) -> None:
    """Refuses a component whose :class:`PreferenceKeys` differ from the query pool's, naming it and the field."""
    keys = query_pool.keys
    named = [("the loss", {name: getattr(loss.tensor_keys, name) for name in accepted_key_names(loss)})]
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
