"""PreferenceKeys: one schema renames every query entry end to end, with the numbers of the default names."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_annopref import (
    AnnotatedPreferenceLoss,
    GroundTruthOracle,
    PreferenceBuffer,
    PreferenceFeedback,
    PreferenceKeys,
    RewardModelEnsemble,
    ScriptedTeacher,
    TrajectoryBuffer,
    sample_queries,
    train_reward_model,
)
from torchrl_annopref.data.keys import resolve_keys
from torchrl_annopref.human import QueryQueue
from torchrl_annopref.queries import select_indices
from torchrl_annopref.teachers import RandomMarks

OBS, ACT, T, EPISODE = 3, 2, 8, 20
DEFAULT = PreferenceKeys()
RENAMED = PreferenceKeys(
    segment_0="left",
    segment_1=("pair", "right"),
    observation="obs",
    action="act",
    env_reward="true_reward",
    explanation="marks",
    annotated="has_marks",
    preference="label",
)


def transitions(start: int, frames: int, renamed: bool) -> TensorDict:
    """``frames`` steps of one env, an episode ending every ``EPISODE`` steps, under either set of names."""
    g = torch.Generator().manual_seed(start)
    obs = torch.randn(frames, OBS, generator=g)
    done = (torch.arange(start, start + frames) % EPISODE == EPISODE - 1).unsqueeze(-1)
    names = ("obs", "act", "true_reward") if renamed else ("observation", "action", "reward")
    return TensorDict(
        {
            names[0]: obs,
            names[1]: torch.rand(frames, ACT, generator=g) * 2 - 1,
            "next": {names[2]: obs[..., :1], "done": done},
        },
        [frames],
    )


def pool(renamed: bool) -> TrajectoryBuffer:
    if renamed:
        return TrajectoryBuffer(10, segment_length=T, keys=RENAMED, reward_key=("next", "true_reward"), seed=0)
    return TrajectoryBuffer(10, segment_length=T, seed=0)


def filled_pool(keys: PreferenceKeys) -> TrajectoryBuffer:
    """A pool of 100 steps (five episodes) under ``keys``' names."""
    queries_pool = pool(keys is RENAMED)
    for start in range(0, 100, 25):
        queries_pool.extend(transitions(start, 25, keys is RENAMED))
    return queries_pool


def loss_module(keys: PreferenceKeys) -> AnnotatedPreferenceLoss:
    ensemble = RewardModelEnsemble(OBS, ACT, num_members=2, num_cells=16, depth=1, seed=0)
    return AnnotatedPreferenceLoss(ensemble, saliency="gradient", generator=torch.Generator().manual_seed(0), keys=keys)


def canonical(td: TensorDict, keys: PreferenceKeys) -> TensorDict:
    return keys.rename(td, DEFAULT)


def assert_same(a: TensorDict, b: TensorDict) -> None:
    assert sorted(map(str, a.keys(True, True))) == sorted(map(str, b.keys(True, True)))
    for key, value in a.items(True, True):
        assert torch.equal(value, b.get(key)), key


def run_by_hand(keys: PreferenceKeys, path) -> tuple:
    """Pool → selection → teacher → oracle → random marks → stored buffer → reward training, under ``keys``."""
    queries_pool = filled_pool(keys)
    loss = loss_module(keys)
    queries = sample_queries(queries_pool, loss.reward_model, 12, "disagreement", large_batch=3)
    labelled = ScriptedTeacher.from_preset("noisy", seed=0, keys=keys)(queries)
    marked = RandomMarks(seed=2, keys=keys)(GroundTruthOracle(seed=1, annotation_prob=0.5, keys=keys)(labelled))
    buffer = PreferenceBuffer(20, path=path, keys=keys)
    buffer.extend(marked)
    history = train_reward_model(loss, buffer, batch_size=5, max_epochs=3, generator=torch.Generator().manual_seed(0))
    return buffer, history, loss.reward_model.state_dict()


def test_the_defaults_are_the_canonical_names_of_every_component():
    assert vars(DEFAULT) == {
        "segment_0": "segment_0",
        "segment_1": "segment_1",
        "observation": "observation",
        "action": "action",
        "env_reward": "env_reward",
        "explanation": "explanation",
        "annotated": "annotated",
        "preference": "preference",
        "proposal": "proposal",
    }
    accepted = AnnotatedPreferenceLoss._AcceptedKeys()
    assert {name: getattr(accepted, name) for name in accepted.__dataclass_fields__} == {
        name: getattr(DEFAULT, name) for name in accepted.__dataclass_fields__
    }
    assert PreferenceKeys(observation=("obs",)) == PreferenceKeys(observation="obs")  # keys are unravelled
    assert RENAMED.segment_entries("observation") == [("left", "obs"), ("pair", "right", "obs")]
    assert RENAMED.replace(preference="y").preference == "y"


@pytest.mark.parametrize(
    "fields, error",
    [
        ({"segment_0": "segment_1"}, "segment_0 and segment_1"),
        ({"preference": "segment_0"}, "segment_0 and preference"),
        ({"segment_1": ("segment_0", "inner")}, "one is inside the other"),
        ({"explanation": "action"}, "action and explanation"),
    ],
)
def test_a_schema_with_clashing_names_is_refused(fields, error):
    with pytest.raises(ValueError, match=error):
        PreferenceKeys(**fields)
    with pytest.raises(TypeError, match="PreferenceKeys.action must be a NestedKey"):
        PreferenceKeys(action=3)


def test_rename_moves_every_entry_and_back():
    td = TensorDict(
        {
            "segment_0": {"observation": torch.zeros(2, T, OBS), "physics": torch.ones(2, T, 4)},
            "segment_1": {"explanation": torch.zeros(2, T, dtype=torch.bool)},
            "preference": torch.ones(2),
            "extra": torch.zeros(2),
        },
        [2],
    )
    renamed = DEFAULT.rename(td, RENAMED)
    assert sorted(map(str, renamed.keys(True, True))) == sorted(
        map(str, [("left", "obs"), ("left", "physics"), ("pair", "right", "marks"), "label", "extra"])
    )
    assert_same(RENAMED.rename(renamed, DEFAULT), td)
    assert DEFAULT.rename(td, PreferenceKeys()) is td  # nothing to do


def test_a_renamed_schema_gives_the_numbers_of_the_default_one(tmp_path):
    default_buffer, default_history, default_params = run_by_hand(DEFAULT, tmp_path / "default")
    buffer, history, params = run_by_hand(RENAMED, tmp_path / "renamed")
    assert ("left", "obs") in buffer[:].keys(True) and "label" in buffer.sample(3).keys()
    assert_same(canonical(buffer[:], RENAMED), default_buffer[:])
    assert 0 < buffer.num_annotated < len(buffer)  # annotation_prob=0.5: both kinds of query went through
    assert history == default_history
    assert all(torch.equal(params[k], default_params[k]) for k in default_params)
    # On disk the names are canonical: either store is read by a buffer of either schema.
    assert_same(PreferenceBuffer.load(tmp_path / "renamed")[:], default_buffer[:])
    assert_same(PreferenceBuffer.load(tmp_path / "default", keys=RENAMED)[:], buffer[:])
    assert buffer.state_dict()["labels"].keys() == default_buffer.state_dict()["labels"].keys()


def make_feedback(keys: PreferenceKeys, **components) -> PreferenceFeedback:
    parts = {
        "query_pool": pool(keys is RENAMED),
        "loss": loss_module(keys),
        "preference_buffer": PreferenceBuffer(30, keys=keys),
        "teacher": ScriptedTeacher.from_preset("oracle", seed=0, keys=keys),
        "oracle": GroundTruthOracle(seed=0, keys=keys),
        **components,
    }
    return PreferenceFeedback(**parts, start_frames=40, every=30, max_queries=30, per_round=10, max_epochs=3, seed=0)


def test_feedback_rounds_over_a_renamed_schema_match_the_default_ones():
    runs = {}
    for keys in (DEFAULT, RENAMED):
        feedback = make_feedback(keys)
        metrics = [feedback(transitions(start, 10, keys is RENAMED)) for start in range(0, 120, 10)]
        runs[keys is RENAMED] = feedback, [m for m in metrics if m is not None]
    (default, default_metrics), (renamed, metrics) = runs[False], runs[True]
    assert len(metrics) == 3 and metrics == default_metrics  # the second and third rounds select by disagreement
    assert_same(canonical(renamed.preference_buffer[:], RENAMED), default.preference_buffer[:])
    assert all(
        torch.equal(v, default.reward_model.state_dict()[k]) for k, v in renamed.reward_model.state_dict().items()
    )
    # The default reward transform reads the transitions where the pool does.
    assert renamed.reward_transform.in_keys == ["obs", "act"]


def test_feedback_refuses_a_component_of_another_schema():
    with pytest.raises(ValueError, match=r"the preference buffer names the query entries differently .*'observation'"):
        make_feedback(RENAMED, preference_buffer=PreferenceBuffer(30))
    with pytest.raises(ValueError, match=r"the loss names .*'preference': \('preference', 'label'\)"):
        make_feedback(RENAMED, loss=loss_module(RENAMED.replace(preference="preference")))
    with pytest.raises(ValueError, match="the oracle names"):
        make_feedback(RENAMED, oracle=GroundTruthOracle(seed=0))


def test_a_mismatched_schema_names_the_missing_key():
    queries = sample_queries(pool_with_episodes(), None, 4, "uniform")  # default names
    with pytest.raises(KeyError, match="queries lack the required entry " + key_pattern("left", "obs")):
        PreferenceBuffer(10, keys=RENAMED).extend(queries)
    with pytest.raises(
        KeyError, match="ScriptedTeacher needs the true per-step reward at " + key_pattern("left", "true_reward")
    ):
        ScriptedTeacher(keys=RENAMED)(queries)
    with pytest.raises(KeyError, match="GroundTruthOracle needs " + key_pattern("left", "true_reward")):
        GroundTruthOracle(keys=RENAMED)(queries)
    with pytest.raises(KeyError, match="query selection needs " + key_pattern("left", "obs")):
        select_indices(queries, loss_module(DEFAULT).reward_model, 2, keys=RENAMED)
    labelled = GroundTruthOracle(seed=0)(ScriptedTeacher(seed=0)(queries))
    with pytest.raises(
        KeyError, match="AnnotatedPreferenceLoss reads " + key_pattern("left", "obs") + ", which the batch lacks"
    ):
        loss_module(RENAMED)(labelled)


def key_pattern(*parts: str) -> str:
    """A regex for the tuple key ``parts`` as a KeyError's message shows it (its quotes escaped)."""
    return r"\(" + ", ".join(rf"\\?'{part}\\?'" for part in parts) + r"\)"


def pool_with_episodes() -> TrajectoryBuffer:
    queries_pool = pool(False)
    queries_pool.extend(transitions(0, 40, False))
    return queries_pool


def test_the_queue_takes_and_returns_the_schema_and_stores_the_canonical_names(tmp_path):
    queries = DEFAULT.rename(pool_with_episodes().sample(2), RENAMED)
    queue = QueryQueue(tmp_path, keys=RENAMED)
    qids = queue.publish(queries)
    queue.add_label(qids[0], "right", [True] + [False] * (T - 1))
    stored = QueryQueue(tmp_path).get(qids[0])["data"]  # what the app reads
    assert ("segment_0", "observation") in stored.keys(True)
    labels = queue.consume()
    assert labels["label"].tolist() == [1.0] and labels["has_marks"].tolist() == [True]
    assert torch.equal(labels["left", "obs"][0], queries["left", "obs"][0])
    assert labels["left", "marks"][0].tolist() == [True] + [False] * (T - 1)
    buffer = PreferenceBuffer(5, keys=RENAMED)
    buffer.extend(labels)
    assert buffer.num_annotated == 1


def test_bad_fields_and_schemas_are_refused_with_their_messages():
    with pytest.raises(ValueError, match=r"^'preference' is not a per-step field of PreferenceKeys; choose one of "):
        PreferenceKeys().segment_entries("preference")
    with pytest.raises(TypeError, match=r"^keys must be a PreferenceKeys, got dict\.$"):
        resolve_keys({"observation": "obs"})


def test_overlapping_names_are_refused_with_the_group_and_the_fix():
    with pytest.raises(ValueError) as error:
        PreferenceKeys(annotated="preference")
    assert str(error.value) == (
        "PreferenceKeys: the roots and per-query entries annotated and preference are both "
        "'preference' (or one is inside the other); give them distinct names."
    )
    with pytest.raises(ValueError) as error:
        PreferenceKeys(action="observation")
    assert str(error.value) == (
        "PreferenceKeys: the per-step entries observation and action are both "
        "'observation' (or one is inside the other); give them distinct names."
    )


def _critic() -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(OBS + ACT, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))


def _labelled(keys: PreferenceKeys) -> TensorDict:
    queries_pool = filled_pool(keys)
    return ScriptedTeacher.from_preset("oracle", seed=0, keys=keys)(sample_queries(queries_pool, None, 6, "uniform"))


@pytest.mark.parametrize("kind", ["ig", "ground_truth", "random"])
def test_the_oracle_factory_passes_the_schema_on(kind):
    from torchrl_annopref.teachers import make_explanation_oracle

    def marks(keys):
        oracle = make_explanation_oracle(kind, seed=1, random_marks_seed=2, critic=_critic(), keys=keys)
        return canonical(oracle(_labelled(keys)), keys)

    renamed, default = marks(RENAMED), marks(DEFAULT)
    assert_same(renamed, default)
    assert renamed.get(("segment_0", "explanation")).any()


def test_the_ig_oracle_reads_a_renamed_schema_and_its_single_key_shorthands():
    from torchrl_annopref.teachers import IntegratedGradientsOracle

    default = IntegratedGradientsOracle(_critic(), seed=1)(_labelled(DEFAULT))
    renamed = IntegratedGradientsOracle(_critic(), seed=1, keys=RENAMED)(_labelled(RENAMED))
    assert_same(canonical(renamed, RENAMED), default)
    # observation_key / action_key rename only those entries of the schema they are given with.
    half = RENAMED.replace(observation="observation", action="action")
    shorthand = IntegratedGradientsOracle(_critic(), seed=1, keys=half, observation_key="obs", action_key="act")
    assert shorthand.keys == RENAMED
    assert_same(canonical(shorthand(_labelled(RENAMED)), RENAMED), default)


def test_single_key_shorthands_rename_only_their_entry():
    # reward_key / preference_key / explanation_key on top of a schema that still has the default
    # names for those entries give the components of the fully renamed schema, and their numbers.
    half = RENAMED.replace(env_reward="env_reward", preference="preference")
    teacher = ScriptedTeacher.from_preset("noisy", seed=0, keys=half, reward_key="true_reward", preference_key="label")
    oracle = GroundTruthOracle(seed=1, keys=half, reward_key="true_reward", preference_key="label")
    marks = RandomMarks(seed=2, keys=RENAMED.replace(explanation="explanation"), explanation_key="marks")
    assert teacher.keys == oracle.keys == marks.keys == RENAMED
    queries = _labelled(RENAMED).exclude("label")
    by_shorthand = marks(oracle(teacher(queries)))
    full = RandomMarks(seed=2, keys=RENAMED)(
        GroundTruthOracle(seed=1, keys=RENAMED)(ScriptedTeacher.from_preset("noisy", seed=0, keys=RENAMED)(queries))
    )
    assert_same(by_shorthand, full)
    assert full.get(("left", "marks")).any()
