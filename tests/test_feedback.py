"""PreferenceFeedback: the schedule, one round end to end, batch shapes, callbacks, the Trainer hook (its checkpoints:
test_feedback_state.py)."""

from __future__ import annotations

import re

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

import torchrl_annopref.hooks.labelling as labelling_module
from torchrl_annopref import (
    AnnotatedPreferenceLoss,
    GroundTruthOracle,
    PreferenceBuffer,
    PreferenceFeedback,
    RewardModelEnsemble,
    ScriptedTeacher,
    TrajectoryBuffer,
)

OBS, ACT, T, EPISODE = 3, 2, 8, 20


def collector_batch(start: int, frames: int, *, num_envs: int | None = None, seed: int = 0, episode: int = EPISODE):
    """A batch as a collector yields it: ``[frames]`` or ``[num_envs, frames]``, episodes of ``episode`` steps
    (env ``i`` of a batched env shifted by ``3 i`` steps, so resets are partial), reward a function of the state."""
    g = torch.Generator().manual_seed(seed * 1000 + start)
    shape = (frames,) if num_envs is None else (num_envs, frames)
    step = torch.arange(start, start + frames)
    if num_envs is not None:
        step = step + 3 * torch.arange(num_envs).unsqueeze(-1)
    obs = torch.randn(*shape, OBS, generator=g)
    return TensorDict(
        {
            "observation": obs,
            "action": torch.rand(*shape, ACT, generator=g) * 2 - 1,
            "next": {"reward": obs[..., :1], "done": (step % episode == episode - 1).unsqueeze(-1)},
        },
        shape,
    )


def make_feedback(tmp_path=None, *, seed=0, replay_buffer=None, teacher=None, **kwargs) -> PreferenceFeedback:
    ensemble = RewardModelEnsemble(OBS, ACT, num_members=2, num_cells=16, depth=1, seed=seed)
    loss = AnnotatedPreferenceLoss(ensemble, explanation="contribution", structural_coef=0.0)
    options = {"start_frames": 40, "every": 30, "max_queries": 25, "per_round": 10, "max_epochs": 3, **kwargs}
    return PreferenceFeedback(
        TrajectoryBuffer(10, segment_length=T, seed=seed),
        loss,
        PreferenceBuffer(options["max_queries"], path=None if tmp_path is None else tmp_path / "labels"),
        ScriptedTeacher.from_preset("oracle", seed=seed) if teacher is None else teacher,
        oracle=GroundTruthOracle(seed=seed),
        replay_buffer=replay_buffer,
        seed=seed,
        **options,
    )


def feed(feedback, total, frames=10, **batch_kwargs):
    """Hands ``total`` frames to ``feedback`` in batches; returns the frames at which rounds ran and their metrics."""
    rounds = []
    for start in range(0, total, frames):
        out = feedback(collector_batch(start, frames, **batch_kwargs))
        if out is not None:
            rounds.append((feedback.frames, out))
    return rounds


def test_rounds_start_after_pretraining_come_every_and_stop_at_the_budget():
    feedback = make_feedback()
    rounds = feed(feedback, 200)
    # First at 40 frames, then 30 frames after each round; 25 queries: 10 + 10 + 5.
    assert [f for f, _ in rounds] == [40, 70, 100]
    assert [m["feedback/queries"] for _, m in rounds] == [10, 20, 25]
    assert [m["feedback/labels"] for _, m in rounds] == [10, 20, 25]  # the oracle teacher skips nothing
    assert feedback.done and not feedback.round_due
    with pytest.raises(RuntimeError, match="budget is spent: 25 of 25"):
        feedback.run_round()


@pytest.mark.parametrize(
    "frames, expected",
    [
        (25, [50, 100, 150]),  # a grid 40, 70, 100, 130 would run at 50, 75, 100
        (7, [42, 77, 112]),  # a grid would run at 42, 70, 105
        (30, [60, 90, 120]),  # a grid would run at 60, 90 (70 is passed at 90), 120 (100 at 120): the same
    ],
)
def test_the_next_round_is_every_frames_after_the_last_one_whatever_the_batch_size(frames, expected):
    # Rounds are due `every` (30) frames after the frame count at which the last one ran, the first at
    # start_frames (40); each runs at the end of the first batch that reaches its due frame. Batch sizes
    # that do not divide `every` tell this schedule from a fixed grid start_frames + k * every.
    feedback = make_feedback()
    due = []
    feedback.register_callback("round_end", lambda fb, metrics: due.append(fb.next_round))
    rounds = feed(feedback, 200, frames=frames)
    ran = [f for f, _ in rounds]
    assert ran == expected
    assert due == [f + 30 for f in expected]
    assert [m["feedback/queries"] for _, m in rounds] == [10, 20, 25]


def test_first_round_is_uniform_then_the_selection(monkeypatch):
    methods = []
    real = labelling_module.sample_queries

    def spy(pool, ensemble, num, method, **kwargs):
        methods.append(method)
        return real(pool, ensemble, num, method, **kwargs)

    monkeypatch.setattr(labelling_module, "sample_queries", spy)
    feed(make_feedback(selection="entropy"), 200)
    assert methods == ["uniform", "entropy", "entropy"]


def test_a_round_stores_marked_labels_trains_the_reward_and_relabels_the_replay_buffer():
    replay = ReplayBuffer(storage=LazyTensorStorage(1000))
    feedback = make_feedback(replay_buffer=replay, max_epochs=20)
    before = {k: v.clone() for k, v in feedback.reward_model.state_dict().items()}
    for start in range(0, 40, 10):
        batch = collector_batch(start, 10)
        replay.extend(batch)
        metrics = feedback(batch)
    assert metrics["feedback/labels"] == 10 and metrics["feedback/annotated"] == 10
    assert feedback.preference_buffer[:]["segment_0", "explanation"].any()
    assert any(not torch.equal(before[k], v) for k, v in feedback.reward_model.state_dict().items())
    assert 0.0 <= metrics["reward/preference_accuracy"] <= 1.0 and metrics["reward/epoch"] >= 0
    stored = replay[:]
    expected = feedback.reward_model.member_rewards(stored["observation"], stored["action"]).mean(0).unsqueeze(-1)
    torch.testing.assert_close(stored["next", "reward"], expected)
    torch.testing.assert_close(stored["next", "env_reward"], stored["observation"][..., :1])  # the true reward kept


def test_batched_envs_with_partial_resets():
    feedback = make_feedback(start_frames=120)
    due = []
    feedback.register_callback("round_end", lambda fb, metrics: due.append(fb.next_round))
    rounds = feed(feedback, 60, frames=15, num_envs=3)
    # 3 envs x 15 steps = 45 frames a batch: the first round is due at 120 (run at 135), the next at 165 (run at 180).
    assert [f for f, _ in rounds] == [135, 180]
    assert due == [165, 210]  # `every` frames after the round that ran, not a grid 120, 150, 180
    assert feedback.frames == 180
    episodes = feedback.query_pool.episodes()
    lengths = sorted(len(ep) for ep in episodes)
    assert all(length <= EPISODE for length in lengths) and lengths.count(EPISODE) >= 6  # 3 envs, 2+ full each
    unpadded = collector_batch(60, 10, num_envs=3)
    unpadded.set(("collector", "mask"), torch.ones(3, 10, dtype=torch.bool))  # a mask without padding is fine
    feedback.extend(unpadded)
    assert feedback.frames == 210


def test_callbacks_run_before_training_and_after_the_round():
    feedback = make_feedback()
    seen = []

    def labelled(fb, metrics):
        seen.append(
            (
                "labelled",
                fb.rounds,
                "reward/loss" in metrics,
                {k: v.clone() for k, v in fb.reward_model.state_dict().items()},
            )
        )

    def round_end(fb, metrics):
        seen.append(("round_end", fb.rounds, "reward/loss" in metrics, None))

    feedback.register_callback("labelled", labelled)
    feedback.register_callback("round_end", round_end)
    initial = {k: v.clone() for k, v in feedback.reward_model.state_dict().items()}
    feed(feedback, 40)
    assert [s[:3] for s in seen] == [("labelled", 1, False), ("round_end", 1, True)]
    assert all(torch.equal(initial[k], v) for k, v in seen[0][3].items())  # labelled: not trained yet
    with pytest.raises(ValueError, match="event must be one of"):
        feedback.register_callback("before_round", labelled)


def test_a_teacher_that_stores_its_labels_is_not_stored_twice():
    class StoringTeacher:
        def __init__(self):
            self.oracle = ScriptedTeacher.from_preset("oracle", seed=0)
            self.buffer = None

        def __call__(self, queries):
            labelled = self.oracle(queries)
            self.buffer.extend(GroundTruthOracle(seed=0)(labelled))
            return labelled

    teacher = StoringTeacher()
    feedback = make_feedback(teacher=teacher)
    feedback.oracle = None
    teacher.buffer = feedback.preference_buffer
    feed(feedback, 40)
    assert len(feedback.preference_buffer) == 10


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"every": 0}, "every must be a positive int"),
        ({"per_round": 2.5}, "per_round must be a positive int"),
        ({"start_frames": -1}, "start_frames must be an int >= 0"),
        ({"selection": "disagrement"}, "selection must be one of"),
        ({"target_accuracy": 0.0}, "target_accuracy must be in"),
    ],
)
def test_bad_arguments_are_refused_by_name(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_feedback(**kwargs)


def test_registered_in_a_torchrl_trainer_it_runs_rounds_on_the_collected_batches():
    from torchrl.collectors import Collector
    from torchrl.envs import DoubleToFloat, GymEnv, StepCounter, TransformedEnv
    from torchrl.trainers import ReplayBufferTrainer, Trainer

    env = TransformedEnv(GymEnv("Pendulum-v1"), DoubleToFloat())
    env.append_transform(StepCounter(max_steps=25))
    env.set_seed(0)
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    ensemble = RewardModelEnsemble(obs_dim, act_dim, num_members=2, num_cells=16, depth=1, seed=0)
    feedback = PreferenceFeedback(
        TrajectoryBuffer(10, segment_length=T, seed=0),
        AnnotatedPreferenceLoss(ensemble, explanation="contribution"),
        PreferenceBuffer(30),
        ScriptedTeacher.from_preset("oracle", seed=0),
        oracle=GroundTruthOracle(seed=0),
        start_frames=50,
        every=50,
        max_queries=30,
        per_round=15,
        max_epochs=2,
        seed=0,
    )
    # A trainer needs a loss and an optimiser; a tiny linear "loss" keeps the test on the hook.
    probe = torch.nn.Linear(1, 1)

    class ProbeLoss(torch.nn.Module):
        def forward(self, batch):
            return TensorDict({"loss_probe": probe(batch["next", "reward"]).pow(2).mean()}, [])

    collector = Collector(env, None, frames_per_batch=25, total_frames=150)
    trainer = Trainer(
        collector=collector,
        total_frames=150,
        frame_skip=1,
        optim_steps_per_batch=1,
        loss_module=ProbeLoss(),
        optimizer=torch.optim.SGD(probe.parameters(), lr=0.0),
        progress_bar=False,
    )
    replay = ReplayBuffer(storage=LazyTensorStorage(500), batch_size=8)
    ReplayBufferTrainer(replay, batch_size=8).register(trainer)
    feedback.replay_buffer = replay
    feedback.register(trainer)
    assert (
        trainer.state_dict()["preference_feedback"]["schedule"]["frames"] == 0
    )  # saved with the trainer's checkpoints
    trainer.train()
    assert (feedback.frames, feedback.rounds, len(feedback.preference_buffer)) == (150, 2, 30)


def test_reset_critic_restores_q_and_targets_and_clears_their_adam_state_after_the_first_round_only():
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torch import nn
    from torchrl.data import Bounded
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
    from torchrl.objectives import SACLoss

    from torchrl_annopref import ResetCritic

    net = nn.Sequential(MLP(in_features=OBS, out_features=2 * ACT, num_cells=[8]), NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(net, ["observation"], ["loc", "scale"]),
        ["loc", "scale"],
        spec=Bounded(-1.0, 1.0, (ACT,)),
        distribution_class=TanhNormal,
    )
    sac = SACLoss(
        actor,
        ValueOperator(MLP(in_features=OBS + ACT, out_features=1, num_cells=[8]), ["observation", "action"]),
        delay_qvalue=True,
    )
    optimizer = torch.optim.Adam(sac.parameters())
    reset = ResetCritic(sac, optimizer)
    initial = sac.qvalue_network_params.data.clone()

    def train_a_step():
        batch = collector_batch(0, 16)
        batch["next", "observation"] = batch["observation"]
        batch["next", "terminated"] = batch["next", "done"]
        out = sac(batch)
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        optimizer.step()
        optimizer.zero_grad()
        sac.target_qvalue_network_params.data.add_(0.5)  # targets moved too

    feedback = make_feedback()
    feedback.register_callback("round_end", reset)
    feedback.extend(collector_batch(0, 40))
    train_a_step()
    actor_before = sac.actor_network_params.data.clone()
    metrics = feedback.run_round()  # round 1: reset
    assert metrics["feedback/critic_reset"] == 1.0
    assert (sac.qvalue_network_params.data == initial).all() and (
        sac.target_qvalue_network_params.data == initial
    ).all()
    assert (sac.actor_network_params.data == actor_before).all()  # the actor is kept
    critic_params = set(map(id, sac.qvalue_network_params.values(True, True)))
    assert not any(id(p) in critic_params for p in optimizer.state) and optimizer.state  # actor's Adam state kept
    train_a_step()
    moved = sac.qvalue_network_params.data.clone()
    assert "feedback/critic_reset" not in feedback.run_round()  # round 2: no reset
    assert (sac.qvalue_network_params.data == moved).all()
    with pytest.raises(AttributeError, match="has no 'value_params'"):
        ResetCritic(sac, params_key="value_params")


def test_a_round_whose_teacher_skips_every_query_stores_nothing_and_trains_nothing():
    feedback = make_feedback(teacher=lambda queries: queries[:0])
    feedback.oracle = lambda labelled: pytest.fail("the oracle was called on no label")
    feedback.extend(collector_batch(0, 40))
    feedback.extend(collector_batch(40, 0))  # an empty batch counts no frame
    assert feedback.frames == 40
    metrics = feedback.run_round()
    assert (metrics["feedback/labels"], metrics["feedback/queries"]) == (0, 10) and "reward/loss" not in metrics


def test_batches_reach_the_pool_as_they_would_one_by_one_and_the_same_td_twice_is_refused():
    direct = TrajectoryBuffer(10, segment_length=T, seed=0)
    feedback = make_feedback()
    for start in range(0, 95, 5):
        batch = collector_batch(start, 5)
        direct.extend(batch)
        feedback.extend(batch)
    episodes = feedback.query_pool.episodes()
    assert len(episodes) == len(direct.episodes()) and all((a == b).all() for a, b in zip(episodes, direct.episodes()))
    batch = collector_batch(95, 5)
    feedback.extend(batch)
    with pytest.raises(ValueError, match="same TensorDict twice"):
        feedback.extend(batch)
    with pytest.raises(ValueError, match="filled from 1 stream"):
        feedback.extend(collector_batch(100, 5, num_envs=2))


def test_labels_stored_before_the_component_are_trained_on_and_not_counted_as_queries(tmp_path):
    first = make_feedback(tmp_path)
    feed(first, 40)  # 10 labels stored under tmp_path
    again = make_feedback(tmp_path)  # a new run over the same stored labels, no state loaded
    assert again.labels_counted == 10 and again.queries_asked == 0
    metrics = feed(again, 40)[0][1]
    assert (metrics["feedback/labels"], metrics["feedback/queries"]) == (20, 10)  # 10 new queries asked


def test_padded_batches_and_a_bad_first_batch_are_refused_at_once():
    feedback = make_feedback()
    padded = collector_batch(0, 10)
    padded.set(("collector", "mask"), torch.arange(10) < 4)
    with pytest.raises(ValueError, match="unpadded batches"):
        feedback.extend(padded)
    with pytest.raises(KeyError, match="lack"):
        feedback.extend(collector_batch(0, 10).exclude("action"))
    assert feedback.frames == 0


def test_reset_critic_waits_for_the_first_round_that_trains_the_reward():
    from types import SimpleNamespace

    from torchrl_annopref import ResetCritic

    critic = SimpleNamespace(
        qvalue_network_params=TensorDict({"weight": torch.zeros(3)}, []),
        target_qvalue_network_params=TensorDict({"weight": torch.zeros(3)}, []),
    )
    answers = iter([0, 10, 10])  # a human teacher who answers nothing in the first round
    teacher = ScriptedTeacher.from_preset("oracle", seed=0)
    feedback = make_feedback(teacher=lambda queries: teacher(queries)[: next(answers)])
    feedback.register_callback("round_end", ResetCritic(critic))
    weights = []
    for start in range(0, 200, 10):
        critic.qvalue_network_params["weight"] += 1.0  # training moves the critic
        if feedback(collector_batch(start, 10)) is not None:
            weights.append((feedback.reward_updates, critic.qvalue_network_params["weight"][0].item()))
    assert weights == [(0, 4.0), (1, 0.0), (2, 3.0)]  # reset at the first trained round (frames 70), not after


# -- what the mutation run found untested (docs/mutation_testing.md) ---------------------------------
def build(**kwargs) -> PreferenceFeedback:
    """A component over a fresh model with only ``kwargs`` given, every other argument its default."""
    ensemble = RewardModelEnsemble(OBS, ACT, num_members=2, num_cells=16, depth=1, seed=0)
    options = {"teacher": ScriptedTeacher(), **kwargs}
    teacher = options.pop("teacher")
    return PreferenceFeedback(
        TrajectoryBuffer(10, segment_length=T, seed=0),
        AnnotatedPreferenceLoss(ensemble),
        PreferenceBuffer(10),
        teacher,
        **options,
    )


def test_the_constructors_defaults_and_arguments_reach_its_parts():
    default = build()
    assert (default.next_round, default.every, default.max_queries, default.per_round) == (0, 20_000, 700, 70)
    assert (default.trainer.batch_size, default.trainer.max_epochs, default.trainer.target_accuracy) == (32, 50, 0.97)
    assert (default.selection, default.first_selection, default.large_batch, default.max_episode_steps) == (
        "disagreement",
        "uniform",
        10,
        None,
    )
    generator = torch.Generator().manual_seed(1)
    given = build(generator=generator, batch_size=5, selection="uniform", first_selection="disagreement")
    assert given.generator is generator and given.trainer.batch_size == 5
    optimizer = torch.optim.SGD(given.reward_model.parameters(), lr=0.1)
    given = build(optimizer=optimizer, large_batch=3, max_episode_steps=20, first_selection="disagreement")
    assert given.optimizer is optimizer
    assert (given.first_selection, given.large_batch, given.max_episode_steps) == ("disagreement", 3, 20)


def test_the_refusals_of_a_batch_are_whole_sentences():
    feedback = make_feedback()
    feedback.extend(collector_batch(0, 5))  # the first batch goes into the pool, the next is held
    batch = collector_batch(5, 5)
    feedback.extend(batch)
    message = (
        "PreferenceFeedback.extend got the same TensorDict twice (a collector with return_same_td=True?): "
        "pass batch.clone()."
    )
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        feedback.extend(batch)
    padded = collector_batch(10, 10)
    padded.set(("collector", "mask"), torch.arange(10) < 4)
    message = (
        "PreferenceFeedback takes unpadded batches: this one has a ('collector', 'mask') with padding "
        "(split_trajs or trajs_per_batch); build the collector without them."
    )
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        feedback.extend(padded)


@pytest.mark.parametrize("num_envs, batches", [(None, 1 + 1024), (2, 1 + 3)])
def test_batches_are_held_and_moved_into_the_pool_in_one_concatenation(num_envs, batches):
    feedback = make_feedback()
    pool = feedback.labelling.query_pool
    extend, sizes = pool.extend, []
    pool.extend = lambda batch: (sizes.append(tuple(batch.batch_size)), extend(batch))[1]
    frames = 1 if num_envs is None else 5
    for start in range(0, batches * frames, frames):
        feedback.extend(collector_batch(start, frames, num_envs=num_envs))
    if num_envs is None:  # the first straight in; 1024 held, then moved at once
        assert sizes == [(1,), (1024,)]
    else:  # the first straight in; the rest held until the pool is read
        assert sizes == [(2, 5)]
        assert len(feedback.query_pool) and sizes == [(2, 5), (2, 15)]
    assert feedback.frames == batches * frames * (num_envs or 1)


def test_a_rounds_metrics_are_the_counters_and_the_last_epochs_training():
    feedback = make_feedback(target_accuracy=None)  # 3 epochs of one minibatch
    metrics = feed(feedback, 40)[0][1]
    counters = {key: value for key, value in metrics.items() if key.startswith("feedback/")}
    assert counters == {"feedback/labels": 10, "feedback/queries": 10, "feedback/annotated": 10, "feedback/rounds": 1}
    assert (metrics["reward/epoch"], metrics["reward/updates"]) == (2, 3)  # the last epoch's
    assert repr(feedback) == "PreferenceFeedback(frames=40, rounds=1, queries_asked=10/25, labels=10, next_round=70)"


def test_a_teacher_or_an_oracles_module_with_other_keys_is_refused_by_name():
    from torch import nn

    from torchrl_annopref import PreferenceKeys

    other = PreferenceKeys(observation="obs")
    fix = "; build every component with the same keys=PreferenceKeys(...)."
    differ = "names the query entries differently from the query pool (theirs, the pool's): "
    message = f"the teacher {differ}{{'observation': ('obs', 'observation')}}{fix}"
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        build(teacher=ScriptedTeacher(keys=other))

    class Wrapped(nn.Module):  # an oracle whose keys are its inner module's
        def __init__(self):
            super().__init__()
            self.inner = GroundTruthOracle(keys=other)

    message = f"the oracle {differ}{{'observation': ('obs', 'observation')}}{fix}"
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        build(oracle=Wrapped())
    assert build(oracle=lambda labelled: labelled).oracle is not None  # a plain callable has no keys to check


def test_reset_critic_state_round_trip_without_targets_and_with_an_optimiser_that_has_no_state():
    from types import SimpleNamespace

    from torchrl_annopref import ResetCritic

    def critic(value):
        return SimpleNamespace(qvalue_network_params=TensorDict({"weight": torch.full((3,), value)}, []))

    message = (
        "SimpleNamespace has no 'target_qvalue_network_params': name its critic parameters with "
        "params_key / target_params_key."
    )
    with pytest.raises(AttributeError, match=f"^{re.escape(message)}$"):
        ResetCritic(critic(0.0))
    first = critic(0.0)
    weight = first.qvalue_network_params["weight"].requires_grad_()
    reset = ResetCritic(first, torch.optim.Adam([weight]), target_params_key=None)
    reset.reset()  # no Adam state yet: nothing to clear
    saved = reset.state_dict()
    assert list(saved) == ["initial"] and torch.equal(saved["initial"]["weight"], torch.zeros(3))
    moved = critic(5.0)
    again = ResetCritic(moved, target_params_key=None)  # built later, from moved weights
    again.load_state_dict(saved)
    again.reset()
    assert torch.equal(moved.qvalue_network_params["weight"], torch.zeros(3))
