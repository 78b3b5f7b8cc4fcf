"""The recipe's config checked at start-up: every key's type, range and choices, what spans keys,
and what ``resume`` may do with what ``run_dir`` holds."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import MissingConfigException
from omegaconf import OmegaConf

from conftest import make_queries
from recipes.config_schema import ConfigError, check_run_dir, validate_config
from recipes.reward_learning import METHODS
from recipes.sac_annopref import run
from test_recipe import tiny_cfg
from torchrl_annopref import AnnotatedPreferenceLoss, RewardModelEnsemble
from torchrl_annopref.human import QueryQueue

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def compose_recipe(*overrides):
    with initialize_config_dir(config_dir=str(RECIPES), version_base="1.3"):
        return compose("config", overrides=list(overrides))


@pytest.mark.parametrize(
    "overrides, episode_steps",
    [
        ((), 1000),  # the paper's experiment
        (("preset=quick",), 250),
        (("+sweeps=paper_grid", "env.name=cheetah-run", "feedback.teacher=myopic", "seed=3"), 1000),
        (("+sweeps=smoke",), 250),
        (("+sweeps=paper_grid", "+sweeps/launcher=slurm"), 1000),
        (("env.backend=gym", "env.name=Pendulum-v1", "env.frame_skip=2"), 100),
    ],
)
def test_every_shipped_config_passes_and_gives_the_episode_length(overrides, episode_steps):
    assert validate_config(compose_recipe(*overrides)) == episode_steps


@pytest.mark.parametrize(
    "override, message",
    [
        ("collector.total_frames=0", "collector.total_frames: Input should be greater than 0 (got 0)"),
        ("collector.total_frames=-5", "collector.total_frames: Input should be greater than 0 (got -5)"),
        ("env.frame_skip=0", "env.frame_skip: Input should be greater than 0 (got 0)"),
        (
            "feedback.selection=disagrement",
            "feedback.selection: Input should be 'uniform', 'disagreement', 'entropy' or 'predictive_entropy' (got 'disagrement')",
        ),
        ("feedback.first_selection=random", "feedback.first_selection: Input should be 'uniform'"),
        (
            "feedback.teacher=oracel",
            "feedback.teacher: Input should be 'oracle', 'noisy', 'mistake', 'skip', 'equal', 'myopic' or 'human'",
        ),
        (
            "feedback.oracle=integrated",
            "feedback.oracle: Input should be 'auto', 'ground_truth', 'ig', 'random' or 'none'",
        ),
        (
            "reward.saliency=smoothgard",
            "reward.saliency: Input should be 'smoothgrad', 'gradient' or 'integrated_gradients'",
        ),
        ("optim.lr=fast", "optim.lr: Input should be a valid number (got 'fast')"),
        ("optim.batch_size=true", "optim.batch_size: Input should be a valid integer (got True)"),
        ("optim.gamma=1.5", "optim.gamma: Input should be less than or equal to 1 (got 1.5)"),
        ("reward.betas=[0.9]", "reward.betas: List should have at least 2 items"),
        ("reward.label_smoothing=1.5", "reward.label_smoothing: Input should be less than or equal to 1 (got 1.5)"),
        (
            "feedback.marks.miss_prob=-0.1",
            "feedback.marks.miss_prob: Input should be greater than or equal to 0 (got -0.1)",
        ),
        ("feedback.human.timeout=0", "feedback.human.timeout: Input should be greater than 0 (got 0)"),
        ("resume=yes", "resume: Input should be False, True or 'auto' (got 'yes')"),
        ("+reward.lr_decay=0.5", "reward.lr_decay: Extra inputs are not permitted (got 0.5)"),
        (
            "feedback.segment_length=60",
            "feedback.segment_length: 60 is longer than an episode (50 steps at env.frame_skip=20)",
        ),
        ("collector.frames_per_batch=3", "collector.frames_per_batch: 3 must divide the episode length (50 steps)"),
        ("optim.utd_ratio=0.5", "optim.utd_ratio: 0.5 x collector.frames_per_batch 1 makes no update per batch"),
        (
            "collector.unsup_frames=250",
            "collector.total_frames: 300 ends before the first feedback round "
            "(init_random_frames + unsup_frames = 300)",
        ),
        ("feedback.oracle=ig", "feedback.expert_path: feedback.oracle=ig needs an expert checkpoint"),
        ("feedback.expert_path=nowhere/expert.pt", "feedback.expert_path: 'nowhere/expert.pt' is not a file"),
        ("env.name=walker-run-fast", "env.name: 'walker-run-fast' is not a dm_control suite task"),
    ],
)
def test_a_bad_value_is_refused_by_its_key_before_anything_is_built_or_written(tmp_path, override, message):
    run_dir = tmp_path / "run"
    with pytest.raises(ConfigError, match="invalid config") as error:
        run(tiny_cfg(run_dir, override))
    assert message in str(error.value)
    assert not run_dir.exists()  # refused before the run directory was made


def test_an_unknown_gym_id_is_named():
    with pytest.raises(ConfigError, match="env.name: 'NoSuchTask-v0' is not a gym task"):
        validate_config(compose_recipe("env.backend=gym", "env.name=NoSuchTask-v0"))


def test_every_problem_is_listed_at_once(tmp_path):
    with pytest.raises(ConfigError) as error:
        validate_config(tiny_cfg(tmp_path, "env.frame_skip=0", "optim.lr=-1", "logger.backend=tensorboard"))
    lines = str(error.value).splitlines()
    assert lines[0] == "invalid config (3 problems):"
    assert sorted(line.split(":")[0].strip() for line in lines[1:]) == ["env.frame_skip", "logger.backend", "optim.lr"]


def test_the_method_groups_are_the_methods_and_an_unknown_one_is_refused_with_the_choices(tmp_path):
    assert {p.stem for p in (RECIPES / "method").glob("*.yaml")} == set(METHODS)
    with pytest.raises(MissingConfigException, match="Could not find 'method/ppo'") as error:
        tiny_cfg(tmp_path, "method=ppo")
    assert all(method in str(error.value) for method in METHODS)  # hydra lists the group's options


@pytest.mark.parametrize(
    "overrides, expected",
    [
        # (method, reward.annotation_coef, reward.structural_coef, reward.explanation, feedback.oracle)
        ((), ("annopref", 0.25, 0.1, "saliency", "auto")),
        (("method=pebble",), ("pebble", 0.0, 0.0, "saliency", "none")),
        (("method=sac",), ("sac", 0.0, 0.0, "saliency", "none")),
        (
            ("method=annopref", "reward.annotation_coef=0.5"),
            ("annopref", 0.5, 0.1, "saliency", "auto"),
        ),  # the user wins
        (
            ("reward.structural_coef=0.3", "method=pebble", "feedback.oracle=random"),
            ("pebble", 0.0, 0.3, "saliency", "random"),
        ),
        (("preset=quick",), ("annopref", 0.25, 0.0, "contribution", "auto")),
        (("preset=quick", "method=pebble"), ("pebble", 0.0, 0.0, "contribution", "none")),
        (("+sweeps=smoke", "method=annopref"), ("annopref", 0.25, 0.1, "saliency", "auto")),
        (("+sweeps=smoke", "method=pebble"), ("pebble", 0.0, 0.0, "saliency", "none")),
        (("+sweeps=paper_grid", "method=pebble"), ("pebble", 0.0, 0.0, "saliency", "none")),
        (("+sweeps=rl_benchmark", "+rl_condition=pebble"), ("pebble", 0.0, 0.0, "contribution", "none")),
        (("+sweeps=rl_benchmark", "+rl_condition=paper"), ("annopref", 0.25, 0.1, "saliency", "auto")),
        (
            ("+sweeps=rl_benchmark", "+rl_condition=contribution_random"),
            ("annopref", 0.25, 0.0, "contribution", "random"),
        ),
    ],
)
def test_the_method_group_sets_what_the_method_implies_in_the_config(overrides, expected):
    cfg = compose_recipe(*overrides)
    r = cfg.reward
    assert (cfg.method, r.annotation_coef, r.structural_coef, r.explanation, cfg.feedback.oracle) == expected


@pytest.mark.parametrize("overrides", [(), ("preset=quick", "env.name=cheetah-run"), ("method=pebble",)])
def test_the_expert_config_is_the_recipes_with_the_sac_method_group(overrides):
    """recipes/train_expert.yaml is config.yaml with ``method`` set to sac by the group, not in code: it composes to
    exactly the recipe's config with ``method=sac`` (zeroed coefficients, no oracle), and the user still wins."""
    with initialize_config_dir(config_dir=str(RECIPES), version_base="1.3"):
        expert = compose("train_expert", overrides=list(overrides))
    assert expert == compose_recipe("method=sac", *overrides)
    if not overrides:
        assert (expert.method, expert.reward.annotation_coef, expert.feedback.oracle) == ("sac", 0.0, "none")
    assert compose_recipe(*overrides).method != "sac"  # the comparison above is not the recipe's own default


@pytest.mark.parametrize("epsilon", [0.0, 0.5, 1.0])
def test_the_config_allows_the_label_smoothing_the_loss_allows(tmp_path, epsilon):
    cfg = tiny_cfg(tmp_path, f"reward.label_smoothing={epsilon}")
    validate_config(cfg)
    assert (
        AnnotatedPreferenceLoss(RewardModelEnsemble(2, 1, num_cells=4), label_smoothing=epsilon).label_smoothing
        == epsilon
    )


def test_a_pebble_run_with_an_annotated_coefficient_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="reward.annotation_coef: method=pebble learns from the preferences alone"):
        validate_config(tiny_cfg(tmp_path, "method=pebble", "reward.annotation_coef=0.25"))


def test_the_choices_a_method_does_not_use_are_not_checked_against_it(tmp_path):
    # SAC on the true reward has no feedback round: a long segment or a late first round are fine.
    validate_config(tiny_cfg(tmp_path, "method=sac", "feedback.segment_length=60", "collector.unsup_frames=250"))


def _make_run(run_dir: Path, *names: str):
    run_dir.mkdir(parents=True)
    for name in names:
        if name == "human":  # the labelling queue, holding one published query
            QueryQueue(run_dir, env_name="walker-walk").publish(make_queries(1, 10))
        elif name == "preferences":
            (run_dir / name).mkdir()
        else:
            (run_dir / name).write_text("")


@pytest.mark.parametrize(
    "holds, resume, outcome",
    [
        ((), "false", False),
        ((), "auto", False),
        ((), "true", "has no checkpoint.pt to continue from"),
        (
            ("checkpoint.pt", "preferences"),
            "false",
            "holds a run (checkpoint.pt, preferences): continue it with resume=true",
        ),
        (("checkpoint.pt",), "true", True),
        (("checkpoint.pt",), "auto", True),
        (("metrics.csv",), "false", "holds a run (metrics.csv)"),
        (("metrics.csv",), "auto", False),
        (("metrics.csv",), "true", "has no checkpoint.pt"),
        (("preferences",), "auto", "holds labels (preferences) but no checkpoint"),
        (("human",), "auto", "holds labels (human) but no checkpoint"),
        (("preferences",), "false", "holds a run (preferences)"),
        (("empty_queue",), "false", False),  # the labelling app started on the directory before the run
    ],
)
def test_resume_against_what_the_run_dir_holds(tmp_path, holds, resume, outcome):
    run_dir = tmp_path / "run"
    if holds == ("empty_queue",):
        run_dir.mkdir()
        QueryQueue(run_dir, env_name="walker-walk")
        assert (run_dir / "human").is_dir()
    elif holds:
        _make_run(run_dir, *holds)
    cfg = tiny_cfg(run_dir, f"resume={resume}")
    if isinstance(outcome, str):
        with pytest.raises(ConfigError, match="run_dir") as error:
            check_run_dir(cfg)
        assert outcome in str(error.value)
    else:
        assert check_run_dir(cfg) is outcome


def test_a_resumed_run_must_keep_its_config_except_what_does_not_change_the_run(tmp_path):
    run_dir = tmp_path / "run"
    _make_run(run_dir, "checkpoint.pt")
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(tiny_cfg(run_dir), resolve=True))
    assert (
        check_run_dir(
            tiny_cfg(
                run_dir,
                "resume=true",
                "threads=2",
                "logger.log_every=10",
                "collector.total_frames=600",
                "stop_after.frames=10",
            )
        )
        is True
    )
    with pytest.raises(ConfigError) as error:
        check_run_dir(tiny_cfg(run_dir, "resume=true", "feedback.teacher=noisy", "reward.lr=0.001"))
    assert str(error.value).splitlines() == [
        f"run_dir {run_dir} holds a run with another config (resume it unchanged, or give another run_dir) (2 problems):",
        "  feedback.teacher: 'oracle' in the stored run, 'noisy' now",
        "  reward.lr: 0.0005 in the stored run, 0.001 now",
    ]


def test_a_run_with_another_teacher_in_the_same_run_dir_adopts_nothing(tmp_path):
    """The issue's case: the same command with another teacher, with and without resume."""
    run(tiny_cfg(tmp_path, "collector.total_frames=150", "feedback.max=4"))
    labels = sorted(p.name for p in (tmp_path / "preferences").rglob("*"))
    metrics = (tmp_path / "metrics.csv").read_text()
    for resume in ("false", "true", "auto"):
        with pytest.raises(ConfigError, match="holds a run"):
            run(
                tiny_cfg(
                    tmp_path,
                    "collector.total_frames=150",
                    "feedback.max=4",
                    "feedback.teacher=noisy",
                    f"resume={resume}",
                )
            )
    assert sorted(p.name for p in (tmp_path / "preferences").rglob("*")) == labels
    assert (tmp_path / "metrics.csv").read_text() == metrics
