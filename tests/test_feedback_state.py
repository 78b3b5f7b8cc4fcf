"""PreferenceFeedback's checkpoints: a resumed component goes on as the uninterrupted one, the labels of a round
that died are used, not asked again, the state's format (version 3, version 2 read, version 1 refused)."""

from __future__ import annotations

import re

import pytest
import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer

from test_feedback import collector_batch, feed, make_feedback
from torchrl_annopref import RewardModelTransform, ScriptedTeacher


def test_a_resumed_component_draws_exactly_what_the_uninterrupted_one_draws(tmp_path):
    whole = make_feedback(tmp_path / "whole")
    feed(whole, 200)

    first = make_feedback(tmp_path / "resumed")
    feed(first, 50)  # one round
    torch.save(first.state_dict(), tmp_path / "feedback.pt")
    resumed = make_feedback(tmp_path / "resumed")  # fresh objects over the same stored labels
    assert len(resumed.preference_buffer) == 10
    resumed.load_state_dict(torch.load(tmp_path / "feedback.pt", weights_only=False))
    for start in range(50, 200, 10):
        resumed(collector_batch(start, 10))
    assert (resumed.rounds, resumed.queries_asked, resumed.frames) == (whole.rounds, whole.queries_asked, whole.frames)
    a, b = whole.preference_buffer[:], resumed.preference_buffer[:]
    assert (a == b).all()
    for key, value in whole.reward_model.state_dict().items():
        torch.testing.assert_close(resumed.reward_model.state_dict()[key], value)


def test_labels_stored_before_a_crash_are_used_not_asked_again(tmp_path):
    feedback = make_feedback(tmp_path)
    feed(feedback, 40)  # round 1
    saved = feedback.state_dict()

    def crash(fb, metrics):
        raise KeyboardInterrupt("killed after storing the labels")

    feedback.register_callback("labelled", crash)
    with pytest.raises(KeyboardInterrupt):
        feed(feedback, 40)  # round 2 stores 10 labels, then dies before training
    asked = []
    teacher = ScriptedTeacher.from_preset("oracle", seed=0)
    resumed = make_feedback(tmp_path, teacher=lambda q: asked.append(q) or teacher(q))
    resumed.load_state_dict(saved)
    assert len(resumed.preference_buffer) == 20
    metrics = resumed.run_round()
    assert asked == [] and metrics["feedback/labels"] == 20 and metrics["feedback/queries"] == 20


def test_a_round_resumed_from_its_stored_labels_goes_on_as_the_uninterrupted_run(tmp_path):
    whole = make_feedback(tmp_path / "whole", max_queries=40)
    feed(whole, 200)

    def until_due(fb, start):
        while not fb.round_due:
            fb.extend(collector_batch(start, 10))
            start += 10
        return start

    def crash(fb, metrics):
        raise KeyboardInterrupt("killed after storing the labels")

    feedback = make_feedback(tmp_path / "resumed", max_queries=40)
    start = until_due(feedback, 0)
    feedback.run_round()
    start = until_due(feedback, start)
    saved = feedback.state_dict()  # round 2 is due: the recipe checkpoints here
    feedback.register_callback("labelled", crash)
    with pytest.raises(KeyboardInterrupt):
        feedback.run_round()  # stores round 2's labels, then dies before training
    resumed = make_feedback(tmp_path / "resumed", max_queries=40)
    resumed.load_state_dict(saved)
    resumed.run_round()  # round 2 from its stored labels
    for t in range(start, 200, 10):
        resumed(collector_batch(t, 10))
    assert resumed.queries_asked == whole.queries_asked == 40
    a, b = whole.preference_buffer[:], resumed.preference_buffer[:]
    assert (a == b).all()  # rounds 3 and 4 drew what the uninterrupted run drew, none of round 2's again


def test_the_state_dict_loads_with_weights_only_and_holds_each_parts_state(tmp_path):
    feedback = make_feedback(tmp_path)
    feed(feedback, 40)  # one round
    torch.save(feedback.state_dict(), tmp_path / "feedback.pt")
    saved = torch.load(tmp_path / "feedback.pt", weights_only=True)
    assert saved["version"] == 3
    assert list(saved) == ["version", "schedule", "query_pool", "labelling", "trainer", "relabelling"]
    assert saved["schedule"] == {"frames": 40, "next_round": 70, "rounds": 1, "queries_asked": 10}
    assert list(saved["labelling"]["teacher"]) == list(saved["labelling"]["oracle"]) == ["_extra_state"]
    assert saved["trainer"]["rounds_trained"] == 1 and saved["trainer"]["loss_generator"] is None
    make_feedback(tmp_path).load_state_dict(saved)


def as_version_2(state: dict) -> dict:
    """The flat dict the component wrote before the round had parts (version 2), from a version 3 state."""
    labelling, trainer = state["labelling"], state["trainer"]
    generator = trainer["loss_generator"]
    return {
        "version": 2,
        **state["schedule"],
        "labels_counted": labelling["labels_counted"],
        "reward_updates": trainer["rounds_trained"],
        "generator": trainer["generator"],
        "query_pool": state["query_pool"],
        "reward_model": trainer["reward_model"],
        "reward_standardization": state["relabelling"]["standardization"],
        "optimizer": trainer["optimizer"],
        "loss_generators": [] if generator is None else [generator],
        "teacher": labelling["teacher"],
        "oracle": labelling["oracle"],
    }


@pytest.mark.parametrize("loss_generator", [False, True])
def test_a_state_of_version_2_resumes_as_the_uninterrupted_run_and_version_1_is_refused(tmp_path, loss_generator):
    def noisy(name, seed):  # its labels draw from its generator; the SmoothGrad loss from the loss's
        feedback = make_feedback(tmp_path / name, seed=seed, teacher=ScriptedTeacher.from_preset("noisy", seed=seed))
        if loss_generator:  # SmoothGrad saliency, its noise from the loss's generator
            feedback.loss.explanation = "saliency"  # the loss's default saliency is SmoothGrad
            feedback.loss.generator = torch.Generator().manual_seed(seed + 7)
        return feedback

    whole = noisy("whole", 0)
    feed(whole, 120)
    first = noisy("resumed", 0)
    feed(first, 50)
    legacy = as_version_2(first.state_dict())
    resumed = noisy("resumed", 5)
    resumed.load_state_dict(legacy)
    for start in range(50, 120, 10):
        resumed(collector_batch(start, 10))
    assert resumed.rounds == whole.rounds == 3 and resumed.reward_updates == 3
    assert (whole.preference_buffer[:] == resumed.preference_buffer[:]).all()
    for key, value in whole.reward_model.state_dict().items():
        torch.testing.assert_close(resumed.reward_model.state_dict()[key], value, rtol=0, atol=0)
    version_1 = {key: value for key, value in legacy.items() if key != "version"}
    with pytest.raises(ValueError, match="has version 1 \\(written before .*reads versions 2 and 3"):
        noisy("resumed", 0).load_state_dict(version_1)
    with pytest.raises(ValueError, match="has version 4; .* reads versions 2 and 3"):
        noisy("resumed", 0).load_state_dict({**first.state_dict(), "version": 4})


def test_load_state_dict_refuses_a_state_of_another_buffer():
    feedback = make_feedback()
    feed(feedback, 40)
    with pytest.raises(ValueError, match="counted 10 stored labels but the preference buffer holds 0"):
        make_feedback().load_state_dict(feedback.state_dict())


def test_a_failed_load_leaves_the_component_as_it_was():
    feedback = make_feedback()
    feed(feedback, 40)
    fresh = make_feedback()
    with pytest.raises(ValueError):
        fresh.load_state_dict(feedback.state_dict())
    assert (fresh.frames, fresh.rounds, fresh.queries_asked, fresh.labels_counted) == (0, 0, 0, 0)


def test_the_reward_transforms_standardisation_is_fit_by_the_round_and_kept_in_the_state_dict(tmp_path):
    def make():  # over the same stored labels
        replay_buffer = ReplayBuffer(storage=LazyTensorStorage(500))
        feedback = make_feedback(tmp_path, replay_buffer=replay_buffer)
        feedback.reward_transform = RewardModelTransform(feedback.reward_model, standardize=True)  # the env's
        return feedback, replay_buffer

    feedback, replay_buffer = make()
    for start in range(0, 100, 10):
        batch = collector_batch(start, 10)
        replay_buffer.extend(batch)
        if feedback(batch) is not None:
            break  # the statistics are of the transitions stored at the round
    assert feedback.rounds == 1
    learned = feedback.reward_model.member_rewards(replay_buffer[:]["observation"], replay_buffer[:]["action"]).mean(0)
    loc, scale = float(learned.mean()), float(learned.std(correction=0))
    assert float(feedback.reward_transform.reward_loc) == pytest.approx(loc, rel=1e-5)
    assert float(feedback.reward_transform.reward_scale) == pytest.approx(scale, rel=1e-5)
    restored, _ = make()
    restored.load_state_dict(feedback.state_dict())
    assert float(restored.reward_transform.reward_scale) == pytest.approx(scale, rel=1e-5)
    assert float(restored.reward_transform.reward_loc) == pytest.approx(loc, rel=1e-5)


def test_the_refusals_of_another_version_are_whole_sentences():
    feedback = make_feedback()
    state = feedback.state_dict()
    message = (
        "this PreferenceFeedback state has version 4; this version of torchrl-annopref reads versions 2 and 3: "
        "resume the run with the torchrl-annopref that wrote it."
    )
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        feedback.load_state_dict({**state, "version": 4})
    generator = torch.Generator().manual_seed(0).get_state()
    two = {**as_version_2(state), "loss_generators": [generator, generator]}
    message = (
        "this version 2 state holds 2 generators of the loss; version 3 keeps one, loss.generator: resume the run "
        "with the torchrl-annopref that wrote it."
    )
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        feedback.load_state_dict(two)
