"""The recipe's config, checked at start-up before any env or network is built.

:func:`validate_config` checks every key of ``config.yaml`` for its type, range or
allowed values (a pydantic model per section, unknown keys refused) and then what
spans keys: the episode length against ``collector.frames_per_batch`` and
``feedback.segment_length``, the first feedback round against ``total_frames``, the
explanation oracle against its expert. :func:`check_run_dir` decides whether a run
starts or resumes, from ``resume`` and what ``run_dir`` holds. Both raise
:class:`ConfigError` listing every problem at once, each under its dotted key.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Literal

import torch
from omegaconf import DictConfig, OmegaConf
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from recipes.envs import BATCHED_ENVS, max_episode_steps
from recipes.reward_learning import METHODS, ORACLES
from torchrl_annopref.device import checked_device
from torchrl_annopref.human.queue import DB_FILE, HUMAN_DIR, QueryQueue
from torchrl_annopref.objectives.annotated_preference import (
    EXPLANATION_MODES,
    LABEL_SMOOTHING_RANGE,
    LOGIT_MODES,
    STRUCTURAL_SCOPES,
)
from torchrl_annopref.queries.selection import SELECTION_METHODS
from torchrl_annopref.saliency import SALIENCY_METHODS
from torchrl_annopref.teachers import PRESETS

PositiveInt = Annotated[int, Field(gt=0)]
NonNegativeInt = Annotated[int, Field(ge=0)]
PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]
Probability = Annotated[float, Field(ge=0, le=1)]

# ``${ceil_div:a,b}``: a / b rounded up, for a sweep that derives one key from another
# (sweeps/rl_benchmark_spread.yaml: the round size from the label budget, so every budget has the same rounds).
OmegaConf.register_new_resolver("ceil_div", lambda a, b: -(-int(a) // int(b)), replace=True)

#: Keys a resumed run may change; any other difference from the stored config is refused.
RESUMABLE_KEYS = (
    "resume",
    "threads",
    "device",
    "keep_freed_memory",
    "logger",
    "stop_after",
    "collector.total_frames",
    "run_dir",
    "expert_out",
    "hydra",
)
#: What in a run directory shows that a run was there (``human``: the labelling queue, once it holds queries).
RUN_MARKERS = ("checkpoint.pt", "preferences", "human", "metrics.csv")


class ConfigError(ValueError):
    """A config that cannot run; the message lists every problem under its dotted key."""


class _Section(BaseModel):
    # strict: no bool for a number, no string for a number; ints are accepted for floats.
    model_config = ConfigDict(strict=True, extra="forbid")


class EnvConfig(_Section):
    backend: Literal["dm_control", "gym"]
    name: Annotated[str, Field(min_length=1)]
    frame_skip: PositiveInt
    num_envs: PositiveInt
    batched: Literal[tuple(BATCHED_ENVS)]
    reward_in_workers: bool
    seed: NonNegativeInt
    eval_seed: NonNegativeInt
    score_max: PositiveFloat | None


class CollectorConfig(_Section):
    total_frames: PositiveInt
    frames_per_batch: PositiveInt
    init_random_frames: NonNegativeInt
    unsup_frames: NonNegativeInt


class NetworkConfig(_Section):
    num_cells: Annotated[list[PositiveInt], Field(min_length=1)]


class OptimConfig(_Section):
    utd_ratio: PositiveFloat
    batch_size: PositiveInt
    lr: PositiveFloat
    alpha_lr: PositiveFloat
    alpha_init: PositiveFloat
    gamma: Probability
    tau: Annotated[float, Field(gt=0, le=1)]
    fast_update: bool
    compile: bool
    compile_mode: Literal["default", "reduce-overhead"]


class ReplayBufferConfig(_Section):
    size: PositiveInt


class PebbleConfig(_Section):
    knn_k: PositiveInt


class RewardConfig(_Section):
    num_members: PositiveInt
    num_cells: PositiveInt
    depth: PositiveInt
    lr: PositiveFloat
    betas: Annotated[list[Annotated[float, Field(ge=0, lt=1)]], Field(min_length=2, max_length=2)]
    weight_decay: NonNegativeFloat
    batch_size: PositiveInt
    max_epochs: PositiveInt
    target_accuracy: Annotated[float, Field(gt=0, le=1)]
    annotation_coef: NonNegativeFloat
    structural_coef: NonNegativeFloat
    smoothgrad_samples: PositiveInt
    smoothgrad_noise: NonNegativeFloat
    label_smoothing: Annotated[float, Field(ge=LABEL_SMOOTHING_RANGE[0], le=LABEL_SMOOTHING_RANGE[1])]
    saliency: Literal[SALIENCY_METHODS]
    logits: Literal[LOGIT_MODES]
    explanation: Literal[EXPLANATION_MODES]
    structural_scope: Literal[STRUCTURAL_SCOPES]
    standardize: bool


class HumanConfig(_Section):
    wait: bool
    timeout: PositiveFloat | None
    min_labels: PositiveInt | None
    poll_interval: PositiveFloat
    propose_marks: bool


class MarksConfig(_Section):
    fraction: Annotated[float, Field(gt=0, le=1)]
    max_marks: PositiveInt | None
    num_spans: PositiveInt | None
    miss_prob: Probability
    stray_prob: Probability


class FeedbackConfig(_Section):
    every: PositiveInt
    per_round: PositiveInt
    max: PositiveInt
    segment_length: PositiveInt
    selection: Literal[SELECTION_METHODS]
    first_selection: Literal[SELECTION_METHODS]
    large_batch: PositiveInt
    max_episodes: PositiveInt
    teacher: Literal[(*PRESETS, "human")]
    human: HumanConfig
    oracle: Literal[ORACLES]
    expert_path: Annotated[str, Field(min_length=1)] | None
    marks: MarksConfig


class RewardQualityConfig(_Section):
    transitions: Annotated[int, Field(ge=2)]
    pairs: PositiveInt


class EvalConfig(_Section):
    every: PositiveInt
    episodes: PositiveInt
    reward_quality: RewardQualityConfig


class CheckpointConfig(_Section):
    every: PositiveInt


class LoggerConfig(_Section):
    backend: Literal["wandb", "csv"]
    mode: Literal["offline", "online", "disabled"]
    project: Annotated[str, Field(min_length=1)]
    log_every: PositiveInt
    progress_bar: bool


class StopAfterConfig(_Section):
    labels: PositiveInt | None
    frames: PositiveInt | None


class RecipeConfig(_Section):
    """The whole of ``config.yaml`` (hydra's own ``hydra`` node aside)."""

    method: Literal[METHODS]
    seed: NonNegativeInt
    threads: PositiveInt | None
    device: Annotated[str, Field(pattern=r"^(auto|cpu|cuda(:\d+)?)$")]
    keep_freed_memory: bool
    run_dir: Annotated[str, Field(min_length=1)]
    resume: Literal[False, True, "auto"]
    expert_out: Annotated[str, Field(min_length=1)]
    sweep_name: str | None = None  # set by the sweeps in sweeps/, which name run_dir after it
    env: EnvConfig
    collector: CollectorConfig
    network: NetworkConfig
    optim: OptimConfig
    replay_buffer: ReplayBufferConfig
    pebble: PebbleConfig
    reward: RewardConfig
    feedback: FeedbackConfig
    eval: EvalConfig
    checkpoint: CheckpointConfig
    logger: LoggerConfig
    stop_after: StopAfterConfig


def validate_config(cfg: DictConfig) -> int:
    """Checks ``cfg``; returns the episode length in agent steps. Raises :class:`ConfigError`."""
    values = OmegaConf.to_container(cfg, resolve=True)
    values.pop("hydra", None)
    problems = []
    try:
        RecipeConfig.model_validate(values)
    except ValidationError as error:
        problems = [_describe(e) for e in error.errors()]
    raise_if_any(problems)
    try:
        episode_steps = max_episode_steps(cfg.env)
    except Exception as error:  # noqa: BLE001 - an unknown gymnasium id, a spec without a time limit
        problems = [f"env.name: {cfg.env.name!r} is not a {cfg.env.backend} task ({error})"]
    raise_if_any(problems)
    raise_if_any(_cross_checks(cfg, episode_steps))
    return episode_steps


def resolve_device(name: str) -> torch.device:
    """The device of a checked ``cfg.device``: ``auto`` is the first CUDA device where there is one, else the
    CPU; ``cuda`` is ``cuda:0`` (with its index, as the modules on it report their device)."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return checked_device(name, "device")


def _describe(error: dict) -> str:
    key = ".".join(str(part) for part in error["loc"])
    if error["type"] == "missing":
        return f"{key}: missing"
    return f"{key}: {error['msg']} (got {error['input']!r})"


def _cross_checks(cfg: DictConfig, episode_steps: int) -> list[str]:
    """What the schema's per-field checks cannot see: the settings that must agree with one another."""
    return _run_checks(cfg, episode_steps) + _feedback_checks(cfg, episode_steps)


def _run_checks(cfg: DictConfig, episode_steps: int) -> list[str]:
    """The environment, the collector's batches, the device and the update agree."""
    problems = []
    env, collector = cfg.env, cfg.collector
    if env.backend == "dm_control":
        from dm_control import suite

        domain, _, task = env.name.partition("-")
        if (domain, task) not in suite.ALL_TASKS:
            problems.append(f"env.name: {env.name!r} is not a dm_control suite task (domain-task, e.g. walker-walk)")
    if env.reward_in_workers and env.num_envs == 1:
        problems.append(
            "env.reward_in_workers: true needs env.num_envs > 1 (a batched env's workers); "
            "with one env the learned reward is computed in this process anyway"
        )
    if collector.frames_per_batch % env.num_envs:
        problems.append(
            f"collector.frames_per_batch: {collector.frames_per_batch} must be a multiple of env.num_envs "
            f"({env.num_envs}): a batch holds the same number of steps of every env"
        )
    elif episode_steps % (collector.frames_per_batch // env.num_envs):
        per_env = "" if env.num_envs == 1 else f" / env.num_envs {env.num_envs} steps per env"
        problems.append(
            f"collector.frames_per_batch: {collector.frames_per_batch}{per_env} must divide the episode "
            f"length ({episode_steps} steps): rounds, evaluations and checkpoints happen at batch ends "
            "that end an episode"
        )
    try:
        resolve_device(cfg.device)  # the library's device check: refuses what this machine lacks
    except ValueError:
        problems.append(
            f"device: {cfg.device!r} is not available here ({torch.cuda.device_count()} CUDA "
            "device(s)); device=auto takes CUDA where there is one, else the CPU"
        )
    if cfg.optim.compile_mode != "default" and not (cfg.optim.compile and cfg.optim.fast_update):
        problems.append(
            f"optim.compile_mode: {cfg.optim.compile_mode} needs optim.compile=true and "
            "optim.fast_update=true (it is a mode of the compiled update)"
        )
    if int(collector.frames_per_batch * cfg.optim.utd_ratio) < 1:
        problems.append(
            f"optim.utd_ratio: {cfg.optim.utd_ratio} x collector.frames_per_batch "
            f"{collector.frames_per_batch} makes no update per batch"
        )
    return problems


def _feedback_checks(cfg: DictConfig, episode_steps: int) -> list[str]:
    """The feedback's settings agree with the method, the episode length and the run's length."""
    problems = []
    env, collector, feedback = cfg.env, cfg.collector, cfg.feedback
    if cfg.method != "sac":
        if feedback.segment_length > episode_steps:
            problems.append(
                f"feedback.segment_length: {feedback.segment_length} is longer than an episode "
                f"({episode_steps} steps at env.frame_skip={env.frame_skip})"
            )
        first_round = collector.init_random_frames + collector.unsup_frames
        if first_round >= collector.total_frames:
            problems.append(
                f"collector.total_frames: {collector.total_frames} ends before the first feedback round "
                f"(init_random_frames + unsup_frames = {first_round}): method={cfg.method} would learn "
                "no reward"
            )
    if cfg.method == "pebble" and (cfg.reward.annotation_coef or cfg.reward.structural_coef):
        problems.append(
            f"reward.annotation_coef: method=pebble learns from the preferences alone, but "
            f"reward.annotation_coef={cfg.reward.annotation_coef} and "
            f"reward.structural_coef={cfg.reward.structural_coef}; set both to 0, or use "
            "method=annopref for an annotated loss at these coefficients"
        )
    if feedback.teacher != "human" and feedback.oracle == "ig" and not feedback.expert_path:
        problems.append(
            "feedback.expert_path: feedback.oracle=ig needs an expert checkpoint "
            "(train one with recipes/train_expert.py)"
        )
    if feedback.expert_path and feedback.oracle in ("auto", "ig") and not os.path.isfile(feedback.expert_path):
        problems.append(f"feedback.expert_path: {feedback.expert_path!r} is not a file")
    return problems


def check_run_dir(cfg: DictConfig) -> bool:
    """Whether the run resumes, from ``cfg.resume`` and what ``cfg.run_dir`` holds.

    ``resume=false`` starts a run and refuses a ``run_dir`` that holds one (so no run
    adopts another's labels or overwrites its metrics); ``resume=true`` continues the
    run there and refuses a ``run_dir`` without a checkpoint; ``resume=auto`` continues
    if there is a checkpoint and starts otherwise (requeued cluster jobs), refusing stored
    labels without a checkpoint. A resumed run must have the stored run's config, except
    for :data:`RESUMABLE_KEYS`. Raises :class:`ConfigError`.
    """
    run_dir = Path(cfg.run_dir)
    has_checkpoint = (run_dir / "checkpoint.pt").exists()
    found = [name for name in RUN_MARKERS if _holds(run_dir, name)]
    if cfg.resume is False and found:
        raise ConfigError(
            f"run_dir {run_dir} holds a run ({', '.join(found)}): continue it with resume=true, "
            "or give another run_dir."
        )
    if cfg.resume is True and not has_checkpoint:
        raise ConfigError(
            f"resume=true, but run_dir {run_dir} has no checkpoint.pt to continue from "
            "(resume=auto starts a run where there is none)."
        )
    if not has_checkpoint:
        labels = [name for name in ("preferences", "human") if name in found]
        if labels:
            raise ConfigError(
                f"run_dir {run_dir} holds labels ({', '.join(labels)}) but no checkpoint: "
                "a new run would adopt them; give another run_dir."
            )
        return False
    stored = run_dir / "config.yaml"
    if stored.exists():
        raise_if_any(
            _changed_keys(OmegaConf.to_container(OmegaConf.load(stored)), OmegaConf.to_container(cfg, resolve=True)),
            f"run_dir {run_dir} holds a run with another config (resume it unchanged, or give another run_dir)",
        )
    return True


def _holds(run_dir: Path, name: str) -> bool:
    if name == "human":  # the app may be started on a run directory before the run: an empty queue is no run
        return (run_dir / HUMAN_DIR / DB_FILE).exists() and QueryQueue(run_dir).counts()["total"] > 0
    return (run_dir / name).exists()


def _changed_keys(stored: dict, current: dict, prefix: str = "") -> list[str]:
    problems = []
    for key in sorted(set(stored) | set(current)):
        dotted = f"{prefix}{key}"
        if dotted in RESUMABLE_KEYS:
            continue
        old, new = stored.get(key), current.get(key)
        if isinstance(old, dict) and isinstance(new, dict):
            problems += _changed_keys(old, new, f"{dotted}.")
        elif old != new:
            problems.append(f"{dotted}: {old!r} in the stored run, {new!r} now")
    return problems


def raise_if_any(problems: list[str], what: str = "invalid config") -> None:
    """Raises :class:`ConfigError` listing ``problems``, one per line, if there are any."""
    if problems:
        raise ConfigError(f"{what} ({len(problems)} problem{'s' * (len(problems) > 1)}):\n  " + "\n  ".join(problems))
