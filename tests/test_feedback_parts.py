"""The feedback round's parts: the schedule, the labelling step, the reward trainer, the relabeller;
each one's state_dict round trip, the schedule against an independent computation, bad arguments."""

from __future__ import annotations

import math
import re

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

import torchrl_annopref.hooks.labelling as labelling_module
from test_feedback import OBS, T, collector_batch, feed, make_feedback
from torchrl_annopref import (
    AnnotatedPreferenceLoss,
    GroundTruthOracle,
    PreferenceBuffer,
    PreferenceFeedback,
    RewardModelEnsemble,
    RewardModelTransform,
    ScriptedTeacher,
    TrajectoryBuffer,
)
from torchrl_annopref.hooks import FeedbackSchedule, LabellingStep, ReplayRelabeller, RewardTrainer


# -- FeedbackSchedule -----------------------------------------------------------------------------
def run_schedule(schedule: FeedbackSchedule, batches) -> list[tuple[int, int]]:
    """(frames, queries) of every round the schedule runs over ``batches`` (frames per batch)."""
    ran = []
    for frames in batches:
        schedule.count(frames)
        if schedule.due:
            ran.append((schedule.frames, schedule.round_size()))
            schedule.round_ran(ran[-1][1])
    return ran


def after_the_last(batch: int, start: int, every: int, rounds: int) -> list[int]:
    """Closed form for batches of ``batch`` frames: the first round at the first batch end >= start
    (the first batch's end if start is 0), each next one ceil(every / batch) batches after it."""
    first = batch * max(1, math.ceil(start / batch))
    return [first + k * batch * math.ceil(every / batch) for k in range(rounds)]


def on_a_grid(batch: int, start: int, every: int, rounds: int) -> list[int]:
    """The schedule it is not: round k at the first batch end >= start + k * every."""
    return [batch * max(1, math.ceil((start + k * every) / batch)) for k in range(rounds)]


@pytest.mark.parametrize(
    "batch, start, every",
    [(25, 40, 30), (7, 40, 30), (30, 40, 30), (1, 0, 5), (64, 1000, 100), (100, 1000, 250), (3, 10, 10)],
)
def test_the_schedule_runs_rounds_every_frames_after_the_last_one(batch, start, every):
    schedule = FeedbackSchedule(start_frames=start, every=every, max_queries=33, per_round=10)
    ran = run_schedule(schedule, [batch] * 400)
    assert [f for f, _ in ran] == after_the_last(batch, start, every, 4)
    assert [q for _, q in ran] == [10, 10, 10, 3]  # the last round asks what is left of the budget
    assert schedule.done and not schedule.due and schedule.queries_asked == 33 and schedule.rounds == 4
    assert schedule.next_round == ran[-1][0] + every


def test_the_batch_sizes_chosen_tell_the_schedule_from_a_fixed_grid():
    # Where the batch divides `every` and `start`, both give the same rounds; elsewhere they differ, which
    # is what the parametrised test above checks the schedule against.
    assert after_the_last(30, 60, 30, 4) == on_a_grid(30, 60, 30, 4)
    assert after_the_last(25, 40, 30, 4) != on_a_grid(25, 40, 30, 4)
    assert after_the_last(7, 40, 30, 4) != on_a_grid(7, 40, 30, 4)
    assert after_the_last(64, 1000, 100, 4) != on_a_grid(64, 1000, 100, 4)


def test_the_schedule_over_batches_of_varying_size():
    # due at 40; run at 45 -> due 75; run at 80 (45 + 35) -> due 110; run at 130 -> due 160.
    schedule = FeedbackSchedule(start_frames=40, every=30, max_queries=30, per_round=10)
    assert run_schedule(schedule, [5, 30, 10, 35, 0, 20, 30, 29]) == [(45, 10), (80, 10), (130, 10)]


def test_a_resumed_schedule_runs_the_rounds_of_one_never_stopped():
    batches = [7] * 60
    whole = run_schedule(FeedbackSchedule(start_frames=40, every=30, max_queries=50, per_round=10), batches)
    first = FeedbackSchedule(start_frames=40, every=30, max_queries=50, per_round=10)
    ran = run_schedule(first, batches[:20])
    resumed = FeedbackSchedule(start_frames=0, every=30, max_queries=50, per_round=10)  # another start
    resumed.load_state_dict(first.state_dict())
    ran += run_schedule(resumed, batches[20:])
    assert ran == whole and len(whole) == 5
    assert resumed.state_dict() == {"frames": 420, "next_round": whole[-1][0] + 30, "rounds": 5, "queries_asked": 50}


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"every": 0}, "every must be a positive int, got 0"),
        ({"per_round": 2.5}, "per_round must be a positive int"),
        ({"max_queries": True}, "max_queries must be a positive int"),
        ({"start_frames": -1}, "start_frames must be an int >= 0"),
    ],
)
def test_the_schedule_refuses_bad_arguments_by_name(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FeedbackSchedule(**kwargs)


def test_the_schedule_refuses_a_spent_budget_negative_frames_and_a_foreign_state():
    schedule = FeedbackSchedule(max_queries=5, per_round=5)
    schedule.round_ran(schedule.round_size())
    with pytest.raises(RuntimeError, match="budget is spent: 5 of 5 queries asked"):
        schedule.round_size()
    with pytest.raises(ValueError, match="frames must be an int >= 0, got -3"):
        schedule.count(-3)
    with pytest.raises(KeyError, match=r"lacks \['next_round', 'rounds', 'queries_asked'\]"):
        schedule.load_state_dict({"frames": 3})


# -- LabellingStep --------------------------------------------------------------------------------
def pool_of(frames: int, seed: int = 0) -> TrajectoryBuffer:
    pool = TrajectoryBuffer(10, segment_length=T, seed=seed)
    pool.extend(collector_batch(0, frames))
    return pool


def labelling_step(buffer: PreferenceBuffer, seed: int = 0, pool=None, **kwargs) -> LabellingStep:
    ensemble = RewardModelEnsemble(OBS, 2, num_members=2, num_cells=8, depth=1, seed=0)
    return LabellingStep(
        pool_of(100) if pool is None else pool,
        ensemble,
        ScriptedTeacher.from_preset("noisy", seed=seed),  # its labels draw from its generator
        buffer,
        oracle=GroundTruthOracle(seed=seed, annotation_prob=0.5),  # so does the oracle
        selection="disagreement",
        large_batch=2,
        **kwargs,
    )


def test_a_resumed_labelling_step_stores_what_one_never_stopped_stores(tmp_path):
    whole = labelling_step(PreferenceBuffer(30))
    assert [whole(8, r) for r in range(3)] == [8, 8, 8]
    first = labelling_step(PreferenceBuffer(30, path=tmp_path / "labels"))
    first(8, 0)
    saved, pool_state = first.state_dict(), first.query_pool.state_dict()
    assert saved["labels_counted"] == 8 and list(saved["teacher"]) == list(saved["oracle"]) == ["_extra_state"]
    resumed = labelling_step(PreferenceBuffer(30, path=tmp_path / "labels"), seed=5)  # other streams until loaded
    resumed.query_pool.load_state_dict(pool_state)
    resumed.load_state_dict(saved)
    assert [resumed(8, r) for r in (1, 2)] == [8, 8]
    a, b = whole.preference_buffer[:], resumed.preference_buffer[:]
    assert (a == b).all() and 0 < int(a["annotated"].sum()) < 24


def test_a_round_stored_by_a_dead_run_is_used_and_its_draws_dropped(tmp_path):
    whole = labelling_step(PreferenceBuffer(30))
    for r in range(3):
        whole(8, r)
    dead = labelling_step(PreferenceBuffer(30, path=tmp_path / "labels"))
    dead(8, 0)
    saved, pool_state = dead.state_dict(), dead.query_pool.state_dict()
    dead(8, 1)  # stored, then the run dies before its state is saved
    resumed = labelling_step(PreferenceBuffer(30, path=tmp_path / "labels"), seed=5)
    resumed.query_pool.load_state_dict(pool_state)
    resumed.load_state_dict(saved)
    assert len(resumed.preference_buffer) == 16 and resumed.labels_counted == 8
    assert resumed(8, 1) == 8 and len(resumed.preference_buffer) == 16  # the dead round's labels, none asked again
    assert resumed(8, 2) == 8
    assert (whole.preference_buffer[:] == resumed.preference_buffer[:]).all()


def test_the_first_round_selects_with_first_selection_and_thresholds_follow_the_pool(monkeypatch):
    methods = []
    real = labelling_module.sample_queries

    def spy(pool, ensemble, num, method, **kwargs):
        methods.append(method)
        return real(pool, ensemble, num, method, **kwargs)

    monkeypatch.setattr(labelling_module, "sample_queries", spy)
    step = labelling_step(PreferenceBuffer(30), max_episode_steps=20)
    step(4, 0)
    step(4, 1)
    assert methods == ["uniform", "disagreement"]
    pool = step.query_pool
    margin = pool.mean_episode_return(last=10) * T / 20  # B-Pref: a segment's share of the recent return
    assert step.teacher.thres_equal == pytest.approx(step.teacher.eps_equal * margin)
    fixed = labelling_step(PreferenceBuffer(30), update_thresholds=False)
    fixed.teacher.update_thresholds(5.0, T, 40)
    fixed(4, 0)
    assert fixed.teacher.margin == pytest.approx(5.0 * T / 40)  # left as set


def test_a_teacher_that_skips_everything_stores_nothing_and_the_oracle_is_not_called():
    step = labelling_step(PreferenceBuffer(30))
    step.teacher = lambda queries: queries[:0]
    step.oracle = lambda labelled: pytest.fail("the oracle was called on no label")
    assert step(5, 0) == 0 and len(step.preference_buffer) == 0


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        ({"selection": "disagrement"}, ValueError, "selection must be one of"),
        ({"first_selection": "best"}, ValueError, "first_selection must be one of"),
        ({"large_batch": 0}, ValueError, "large_batch must be a positive int"),
        ({"max_episode_steps": 0}, ValueError, "max_episode_steps must be a positive int"),
        ({"update_thresholds": "yes"}, TypeError, "update_thresholds must be a bool"),
    ],
)
def test_the_labelling_step_refuses_bad_arguments_by_name(kwargs, error, message):
    ensemble = RewardModelEnsemble(OBS, 2, num_cells=8, depth=1, seed=0)
    with pytest.raises(error, match=message):
        LabellingStep(pool_of(40), ensemble, ScriptedTeacher(), PreferenceBuffer(10), **kwargs)


def test_the_labelling_step_refuses_a_bad_call_and_a_state_of_another_buffer():
    step = labelling_step(PreferenceBuffer(30))
    with pytest.raises(ValueError, match="num_queries must be a positive int, got 0"):
        step(0, 0)
    with pytest.raises(ValueError, match="round_index must be an int >= 0, got -1"):
        step(3, -1)
    step(3, 0)
    fresh = labelling_step(PreferenceBuffer(30))
    with pytest.raises(ValueError, match="counted 3 stored labels but the preference buffer holds 0"):
        fresh.load_state_dict(step.state_dict())
    assert fresh.labels_counted == 0


# -- RewardTrainer --------------------------------------------------------------------------------
def labels(n: int, seed: int) -> TensorDict:
    """``n`` marked labels of random segments whose preference follows the first observation feature."""
    g = torch.Generator().manual_seed(seed)

    def segment():
        return {
            "observation": torch.randn(n, T, OBS, generator=g),
            "action": torch.rand(n, T, 2, generator=g),
            "explanation": torch.rand(n, T, generator=g) < 0.2,
        }

    data = TensorDict({"segment_0": segment(), "segment_1": segment()}, [n])
    returns = [data[s, "observation"][..., 0].sum(-1) for s in ("segment_0", "segment_1")]
    data["preference"] = (returns[1] > returns[0]).float()
    data["annotated"] = torch.ones(n, dtype=torch.bool)
    return data


def reward_trainer(seed: int, **kwargs) -> RewardTrainer:
    ensemble = RewardModelEnsemble(OBS, 2, num_members=2, num_cells=8, depth=1, seed=seed)
    loss = AnnotatedPreferenceLoss(ensemble, smoothgrad_samples=2, generator=torch.Generator().manual_seed(seed + 1))
    return RewardTrainer(loss, batch_size=8, seed=seed, **kwargs)


@pytest.mark.parametrize("rule", [{"max_epochs": 3}, {"updates_per_round": 5}])
def test_a_resumed_reward_trainer_trains_as_one_never_stopped(rule):
    def rounds(trainer, buffer, first, last):
        for r in range(first, last):
            buffer.extend(labels(12, seed=r))
            trainer(buffer)

    whole, whole_buffer = reward_trainer(0, **rule), PreferenceBuffer(40)
    rounds(whole, whole_buffer, 0, 3)
    first, buffer = reward_trainer(0, **rule), PreferenceBuffer(40)
    rounds(first, buffer, 0, 1)
    saved = first.state_dict()
    assert list(saved) == ["rounds_trained", "generator", "reward_model", "optimizer", "loss_generator"]
    resumed = reward_trainer(9, **rule)  # other weights and streams until loaded
    resumed.load_state_dict(saved)
    rounds(resumed, buffer, 1, 3)
    assert resumed.rounds_trained == whole.rounds_trained == 3
    for key, value in whole.loss.reward_model.state_dict().items():
        assert torch.equal(resumed.loss.reward_model.state_dict()[key], value), key


@pytest.mark.parametrize("num_labels, batch_size, updates", [(40, 16, 7), (40, 16, 3), (64, 32, 20), (5, 8, 4)])
def test_updates_per_round_sets_the_epochs_from_the_minibatches(num_labels, batch_size, updates):
    minibatches = -(-num_labels // batch_size)  # ceil, computed apart from the trainer
    epochs = -(-updates // minibatches)
    trainer = reward_trainer(0, updates_per_round=updates, target_accuracy=None)
    trainer.batch_size = batch_size
    buffer = PreferenceBuffer(num_labels)
    buffer.extend(labels(num_labels, seed=0))
    history = trainer(buffer)
    assert trainer.epochs(num_labels) == len(history) == epochs
    assert history[-1]["updates"] == epochs * minibatches >= updates


def test_a_fixed_number_of_updates_and_the_accuracy_stop():
    buffer = PreferenceBuffer(40)
    buffer.extend(labels(40, seed=0))
    fixed = reward_trainer(0, max_epochs=7, target_accuracy=None, max_updates=7)
    assert fixed(buffer)[-1]["updates"] == 7  # stopped within the second epoch of 5 minibatches
    stopped = reward_trainer(0, max_epochs=200, target_accuracy=0.5)
    history = stopped(buffer)
    assert history[-1]["preference_accuracy"] >= 0.5 and all(h["preference_accuracy"] < 0.5 for h in history[:-1])
    assert reward_trainer(0).max_epochs == 50  # training.MAX_EPOCHS


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"max_epochs": 3, "updates_per_round": 5}, "max_epochs or updates_per_round, not both"),
        ({"batch_size": 0}, "batch_size must be a positive int"),
        ({"updates_per_round": 0}, "updates_per_round must be a positive int"),
        ({"max_updates": -1}, "max_updates must be a positive int"),
        ({"target_accuracy": 0.0}, "target_accuracy must be in"),
    ],
)
def test_the_reward_trainer_refuses_bad_arguments_by_name(kwargs, message):
    loss = AnnotatedPreferenceLoss(RewardModelEnsemble(OBS, 2, num_cells=8, depth=1, seed=0))
    with pytest.raises(ValueError, match=message):
        RewardTrainer(loss, **kwargs)


def test_a_trainer_state_refuses_a_loss_built_without_the_saved_generator():
    saved = reward_trainer(0).state_dict()
    no_generator = RewardTrainer(AnnotatedPreferenceLoss(RewardModelEnsemble(OBS, 2, num_cells=8, depth=1, seed=0)))
    with pytest.raises(ValueError, match="the saved loss had a random generator; this loss has none"):
        no_generator.load_state_dict(saved)
    assert no_generator.rounds_trained == 0


# -- ReplayRelabeller -----------------------------------------------------------------------------
def test_the_relabeller_rewrites_the_replay_buffer_and_its_state_restores_the_statistics_in_place():
    ensemble = RewardModelEnsemble(OBS, 2, num_members=2, num_cells=8, depth=1, seed=0)
    replay = ReplayBuffer(storage=LazyTensorStorage(100))
    replay.extend(collector_batch(0, 40))
    relabeller = ReplayRelabeller(RewardModelTransform(ensemble, standardize=True), replay)
    relabeller()
    stored = replay[:]
    learned = ensemble.mean_reward(stored["observation"], stored["action"]).detach()
    loc, scale = learned.mean(), learned.std(correction=0)
    torch.testing.assert_close(stored["next", "reward"].squeeze(-1), (learned - loc) / scale)
    saved = relabeller.state_dict()
    assert sorted(saved["standardization"]) == ["reward_loc", "reward_scale"]  # not the ensemble's weights
    transform = RewardModelTransform(ensemble, standardize=True)
    shared = transform.reward_scale  # a clone of the transform shares this tensor
    ReplayRelabeller(transform).load_state_dict(saved)
    assert float(shared) == pytest.approx(float(scale)) and float(transform.reward_loc) == pytest.approx(float(loc))
    ReplayRelabeller(transform)()  # no replay buffer: nothing to do


# -- the facade over its parts --------------------------------------------------------------------
def parts(seed=0):
    ensemble = RewardModelEnsemble(OBS, 2, num_members=2, num_cells=16, depth=1, seed=seed)
    loss = AnnotatedPreferenceLoss(ensemble, explanation="contribution", structural_coef=0.0)
    labelling = LabellingStep(
        TrajectoryBuffer(10, segment_length=T, seed=seed),
        ensemble,
        ScriptedTeacher.from_preset("oracle", seed=seed),
        PreferenceBuffer(25),
        oracle=GroundTruthOracle(seed=seed),
    )
    schedule = FeedbackSchedule(start_frames=40, every=30, max_queries=25, per_round=10)
    return (
        schedule,
        labelling,
        RewardTrainer(loss, max_epochs=3, seed=seed),
        ReplayRelabeller(RewardModelTransform(ensemble)),
    )


def test_from_parts_runs_the_rounds_the_constructor_runs_and_refuses_parts_of_two_models():
    built = make_feedback()
    composed = PreferenceFeedback.from_parts(*parts())
    a, b = feed(built, 200), feed(composed, 200)
    assert a == b and len(a) == 3
    assert (built.preference_buffer[:] == composed.preference_buffer[:]).all()
    schedule, labelling, _, relabelling = parts()
    other = parts(seed=1)[2]
    with pytest.raises(ValueError, match="another reward model than the trainer trains"):
        PreferenceFeedback.from_parts(schedule, labelling, other, relabelling)


def test_the_facades_attributes_are_its_parts():
    feedback = make_feedback()
    feed(feedback, 40)
    assert (feedback.frames, feedback.rounds, feedback.queries_asked) == (40, 1, 10)
    assert feedback.frames is feedback.schedule.frames and feedback.labels_counted == feedback.labelling.labels_counted
    assert feedback.reward_updates == feedback.trainer.rounds_trained == 1
    replay = ReplayBuffer(storage=LazyTensorStorage(10))
    feedback.replay_buffer = replay
    assert feedback.relabelling.replay_buffer is replay and feedback.loss is feedback.trainer.loss


# -- what the mutation run found untested (docs/mutation_testing.md) ---------------------------------
def test_the_schedules_defaults_and_its_refusal_of_a_negative_round():
    schedule = FeedbackSchedule()
    assert (schedule.next_round, schedule.every, schedule.max_queries, schedule.per_round) == (0, 20_000, 700, 70)
    schedule.round_ran(0)  # a round that asked nothing (a human teacher's) counts as a round
    assert (schedule.rounds, schedule.queries_asked, schedule.next_round) == (1, 0, 20_000)
    with pytest.raises(ValueError, match=r"^queries must be an int >= 0, got -1\.$"):
        schedule.round_ran(-1)
    assert repr(schedule) == (
        "FeedbackSchedule(frames=0, next_round=20000, rounds=1, queries_asked=0/700, every=20000, per_round=70)"
    )


class RoundTeacher:
    """A teacher with ``label_round`` (as the human teacher), scripted underneath; records the rounds it was
    asked for, stores its labels itself when given the buffer, and has a state and a ``finish``."""

    def __init__(self, buffer=None, late: int = 0):
        self.scripted, self.buffer, self.late = ScriptedTeacher.from_preset("oracle", seed=0), buffer, late
        self.rounds: list[int] = []
        self.state = {"answered": 0}

    def __call__(self, queries):
        raise AssertionError("a teacher with label_round is asked through it")

    def label_round(self, queries, round_index):
        self.rounds.append(round_index)
        labelled = self.scripted(queries)
        self.state["answered"] += len(labelled)
        self.last = labelled
        if self.buffer is not None:
            self.buffer.extend(labelled)
        return labelled

    def finish(self):  # ``late`` answers arrived after the last round (here: the last round's first ones again)
        if self.late:
            self.buffer.extend(self.last[: self.late])

    def state_dict(self):
        return dict(self.state)

    def load_state_dict(self, state):
        self.state = dict(state)


def spy_on_selection(monkeypatch) -> list[tuple[str, dict]]:
    calls = []
    real = labelling_module.sample_queries

    def spy(pool, ensemble, num, method, **kwargs):
        calls.append((method, kwargs))
        return real(pool, ensemble, num, method, **kwargs)

    monkeypatch.setattr(labelling_module, "sample_queries", spy)
    return calls


def round_step(buffer, teacher, **kwargs) -> LabellingStep:
    ensemble = RewardModelEnsemble(OBS, 2, num_members=2, num_cells=8, depth=1, seed=0)
    return LabellingStep(pool_of(100), ensemble, teacher, buffer, large_batch=2, **kwargs)


@pytest.mark.parametrize("stores_itself", [False, True])
def test_a_teacher_with_label_round_is_asked_each_round_by_its_index(monkeypatch, stores_itself):
    calls = spy_on_selection(monkeypatch)
    buffer = PreferenceBuffer(30)
    teacher = RoundTeacher(buffer if stores_itself else None)
    step = round_step(buffer, teacher)
    assert step.stores_itself is stores_itself
    assert [step(4, r) for r in (0, 1)] == [4, 4] and len(buffer) == 8  # each label stored once
    assert teacher.rounds == [0, 1] and [c[0] for c in calls] == ["uniform", "disagreement"]
    assert all(kwargs == {"large_batch": 2} for _, kwargs in calls)
    assert (buffer[:]["preference"] == teacher.scripted(buffer[:])["preference"]).all()  # the drawn queries


def test_a_round_a_dead_run_stored_is_drawn_again_with_the_first_rounds_selection(monkeypatch, tmp_path):
    dead = labelling_step(PreferenceBuffer(30, path=tmp_path / "labels"))
    dead(8, 0)  # stored; the run dies before any state is saved
    calls = spy_on_selection(monkeypatch)
    resumed = labelling_step(PreferenceBuffer(30, path=tmp_path / "labels"))
    resumed.labels_counted = 0  # the state of a run that saved none
    assert resumed(8, 0) == 8 and len(resumed.preference_buffer) == 8  # the dead round's labels, none asked
    assert [c[0] for c in calls] == ["uniform"]


def test_the_labelling_step_saves_and_loads_its_teachers_state_and_none_for_a_plain_callable():
    step = round_step(PreferenceBuffer(30), RoundTeacher())
    assert step.update_thresholds is True  # the default
    step(4, 0)
    saved = step.state_dict()
    assert saved == {"labels_counted": 4, "teacher": {"answered": 4}, "oracle": None}
    other = round_step(step.preference_buffer, RoundTeacher())
    other.load_state_dict(saved)
    assert other.teacher.state == {"answered": 4} and other.labels_counted == 4
    plain = round_step(PreferenceBuffer(30), lambda queries: queries[:0])
    assert plain.state_dict() == {"labels_counted": 0, "teacher": None, "oracle": None}
    plain.load_state_dict(plain.state_dict())  # nothing to load into a callable without state


def test_finish_stores_the_teachers_late_answers_and_counts_them():
    buffer = PreferenceBuffer(30)
    step = round_step(buffer, RoundTeacher(buffer, late=3))
    step(4, 0)
    assert step.finish() == 3 and step.labels_counted == len(buffer) == 7
    assert round_step(PreferenceBuffer(30), lambda queries: queries).finish() == 0  # no finish: nothing stored


def test_the_teachers_thresholds_follow_the_mean_return_of_the_last_ten_episodes():
    batch = collector_batch(0, 15 * 20)  # 15 episodes of 20 steps
    pool = TrajectoryBuffer(20, segment_length=T, seed=0)
    pool.extend(batch)
    returns = batch["next", "reward"].reshape(15, 20).sum(-1)  # apart from the pool
    step = labelling_step(PreferenceBuffer(30), pool=pool)
    step(4, 0)
    assert step.teacher.margin == pytest.approx(float(returns[-10:].mean()) * T / 20, rel=1e-5)
    assert float(returns[-10:].mean()) != pytest.approx(float(returns[-11:].mean()), rel=1e-2)  # the test can tell


def test_the_reward_trainers_defaults_and_the_arguments_it_is_given():
    loss = AnnotatedPreferenceLoss(RewardModelEnsemble(OBS, 2, num_cells=8, depth=1, seed=0))
    default = RewardTrainer(loss)
    assert (default.batch_size, default.max_epochs, default.target_accuracy, default.updates_per_round) == (
        32,
        50,
        0.97,
        None,
    )
    optimizer = torch.optim.SGD(loss.reward_model.parameters(), lr=0.1)
    generator = torch.Generator().manual_seed(3)
    given = RewardTrainer(loss, optimizer, max_epochs=3, generator=generator)
    assert given.optimizer is optimizer and given.generator is generator and given.max_epochs == given.epochs(9) == 3
    assert RewardTrainer(loss, updates_per_round=4).max_epochs is None
    assert repr(given) == (
        "RewardTrainer(max_epochs=3, batch_size=32, target_accuracy=0.97, max_updates=None, rounds_trained=0)"
    )
    assert repr(RewardTrainer(loss, batch_size=8, target_accuracy=None, max_updates=9, updates_per_round=4)) == (
        "RewardTrainer(updates=4, batch_size=8, target_accuracy=None, max_updates=9, rounds_trained=0)"
    )


def test_the_reward_trainer_steps_its_own_optimiser():
    buffer = PreferenceBuffer(40)
    buffer.extend(labels(16, seed=0))
    trainer = reward_trainer(0, max_epochs=1, target_accuracy=None)
    assert not trainer.optimizer.state
    trainer(buffer)
    params = list(trainer.loss.reward_model.parameters())
    assert all(trainer.optimizer.state[p]["step"] == 2 for p in params)  # 16 labels in minibatches of 8


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (
            {"max_epochs": 3, "updates_per_round": 5},
            "give max_epochs or updates_per_round, not both: updates_per_round sets the epochs of each round.",
        ),
        ({"max_epochs": 0}, "max_epochs must be a positive int, got 0."),
        ({"target_accuracy": 1.5}, "target_accuracy must be in (0, 1], got 1.5."),
    ],
)
def test_the_reward_trainer_refuses_bad_arguments_with_the_whole_message(kwargs, message):
    loss = AnnotatedPreferenceLoss(RewardModelEnsemble(OBS, 2, num_cells=8, depth=1, seed=0))
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        RewardTrainer(loss, **kwargs)


def test_a_trainer_state_refuses_the_other_generator_with_the_whole_message():
    fix = "build the loss as the saved run did (AnnotatedPreferenceLoss(generator=...))."
    with_generator = reward_trainer(0)
    without = RewardTrainer(AnnotatedPreferenceLoss(RewardModelEnsemble(OBS, 2, num_cells=8, depth=1, seed=0)))
    message = f"the saved loss had a random generator; this loss has none: {fix}"
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        without.load_state_dict(with_generator.state_dict())
    message = f"the saved loss had no random generator; this loss has one: {fix}"
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        with_generator.load_state_dict(without.state_dict())


def test_a_loss_without_a_generator_attribute_is_saved_with_none():
    from types import SimpleNamespace

    ensemble = RewardModelEnsemble(OBS, 2, num_cells=8, depth=1, seed=0)
    trainer = RewardTrainer(SimpleNamespace(reward_model=ensemble), torch.optim.SGD(ensemble.parameters(), lr=0.1))
    assert trainer.state_dict()["loss_generator"] is None


def test_the_facades_attribute_is_read_and_written_on_its_part():
    from types import SimpleNamespace

    from torchrl_annopref.hooks.feedback import _part_attribute

    class Facade:
        value = _part_attribute("part", "value", "The part's value.")

    facade = Facade()
    facade.part = SimpleNamespace(value=1)
    assert facade.value == 1
    facade.value = 2
    assert facade.part.value == 2 and vars(facade) == {"part": facade.part}  # written on the part, not the facade
    assert Facade.value.__doc__ == "The part's value."


def test_parts_of_two_models_are_refused_with_the_whole_message():
    schedule, labelling, _, relabelling = parts()
    message = (
        "the labelling step selects queries with another reward model than the trainer trains: build "
        "LabellingStep with the trainer's loss.reward_model."
    )
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        PreferenceFeedback.from_parts(schedule, labelling, parts(seed=1)[2], relabelling)
