"""Builders for the annotated-PEBBLE recipe: environments, replay, reward learning, feedback.

``sac_annopref.py`` reads top to bottom and calls these; ``train_expert.py`` and
``benchmarks/bench_recipe.py`` reuse the same builders. The SAC agent is in ``sac_agent.py``.
"""

from __future__ import annotations

import ctypes
import math
import shutil
import uuid
import warnings
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import (
    CatTensors,
    Compose,
    DMControlEnv,
    DoubleToFloat,
    EnvBase,
    GymEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_annopref import (
    AnnotatedPreferenceLoss,
    GroundTruthOracle,
    IntegratedGradientsOracle,
    MarkRestrictions,
    PreferenceBuffer,
    RewardModelEnsemble,
    RewardModelTransform,
    ScriptedTeacher,
    TrajectoryBuffer,
    make_reward_optimizer,
    sample_queries,
    train_reward_model,
)
from torchrl_annopref.human import DMCPhysicsState, HumanTeacher
from torchrl_annopref.teachers import RandomMarks, load_expert_critic

METHODS = ("annopref", "pebble", "sac")


# -- environments ----------------------------------------------------------------
def keep_freed_memory() -> bool:
    """Asks glibc's malloc to keep freed memory for reuse instead of unmapping it.

    The annotated reward batch allocates ~190 MB intermediates; by default each is a
    fresh ``mmap`` the kernel zero-fills page by page, which cost 1.3-1.5x the batch's
    time on the project's CPU (docs/benchmarks.md). Peak RSS grows by a few GB.
    Returns False (and changes nothing) where the C library is not glibc.
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_max = -1, -4  # mallopt parameters from glibc's malloc.h
    return bool(libc.mallopt(m_mmap_max, 0)) and bool(libc.mallopt(m_trim_threshold, 2**30))


def make_base_env(env_cfg) -> TransformedEnv:
    """The task with TorchRL's standard transforms: one float32 ``"observation"``, a step counter.

    ``env_cfg.backend`` is ``dm_control`` (``env_cfg.name`` = ``domain-task``, e.g.
    ``walker-walk``; the observation dict is concatenated) or ``gym`` (a gymnasium id).
    """
    if env_cfg.backend == "dm_control":
        domain, task = env_cfg.name.split("-", 1)
        base = DMControlEnv(domain, task, frame_skip=env_cfg.frame_skip)
        obs_keys = [k for k in base.observation_spec.keys() if k != "pixels"]
        transforms = [CatTensors(in_keys=obs_keys, out_key="observation"), DoubleToFloat()]
    elif env_cfg.backend == "gym":
        base = GymEnv(env_cfg.name, frame_skip=env_cfg.frame_skip)
        transforms = [DoubleToFloat()]
    else:
        raise ValueError(f"env.backend must be 'dm_control' or 'gym', got {env_cfg.backend!r}.")
    return TransformedEnv(base, Compose(*transforms, StepCounter()))


def make_env(
    env_cfg, seed: int, reward_model: RewardModelEnsemble | None = None, *, record_physics: bool = False
) -> TransformedEnv:
    """A seeded env; with ``reward_model`` its ``("next", "reward")`` is the learned one.

    The :class:`~torchrl_annopref.RewardModelTransform` goes last (outermost), so the
    true reward is kept as ``("next", "env_reward")``. ``record_physics`` adds dm_control's
    physics state as ``"physics"`` at every step, which the labelling app renders clips from.
    """
    env = make_base_env(env_cfg)
    if record_physics:
        if env_cfg.backend != "dm_control":
            raise ValueError("feedback.teacher=human renders clips from dm_control: env.backend must be dm_control.")
        env.append_transform(DMCPhysicsState())
    if reward_model is not None:
        env.append_transform(RewardModelTransform(reward_model))
    env.set_seed(seed)
    return env


def env_dims(env_cfg) -> tuple[int, int]:
    """(observation size, action size) of the task."""
    env = make_base_env(env_cfg)
    dims = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    env.close()
    return dims


def max_episode_steps(env_cfg) -> int:
    """Steps per episode at the time limit (DMC: 1000 physics steps / frame_skip)."""
    if env_cfg.backend == "dm_control":
        return math.ceil(1000 / env_cfg.frame_skip)
    import gymnasium

    return math.ceil(gymnasium.spec(env_cfg.name).max_episode_steps / env_cfg.frame_skip)


# What the SAC update, PEBBLE's relabelling and its state-entropy reward read from a transition; the
# rest the env writes (step counts, truncation, the flags at t) is not stored: less memory, less to copy.
REPLAY_KEYS = (
    "observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
    ("next", "terminated"), ("next", "env_reward"), ("next", "reward_std"),
)


def make_replay_buffer(cfg) -> ReplayBuffer:
    """A uniform replay buffer on a CPU ``LazyTensorStorage`` (store transitions' ``REPLAY_KEYS``)."""
    return ReplayBuffer(storage=LazyTensorStorage(cfg.replay_buffer.size), batch_size=cfg.optim.batch_size)


# A run's replay buffer is saved to a new folder under run_dir/replay_buffer each time, and the
# checkpoint names the folder: replacing the checkpoint commits the pair, so a run killed while
# saving resumes from the previous checkpoint and its intact buffer.
def save_replay_buffer(replay_buffer: ReplayBuffer, run_dir: Path) -> str:
    """Writes ``replay_buffer`` to a new folder under ``run_dir/replay_buffer``; returns its name."""
    root = Path(run_dir) / "replay_buffer"
    root.mkdir(parents=True, exist_ok=True)
    folder = root / f"save-{uuid.uuid4().hex[:12]}"
    folder.mkdir()  # with the user's umask, unlike mkdtemp's private 0700
    with warnings.catch_warnings():
        # TorchRL's loads() does not restore the write cursor, and dumps() warns until the next add;
        # the cursor only matters to save hooks, which this buffer has none of.
        warnings.filterwarnings("ignore", message="last_cursor is None")
        replay_buffer.dumps(folder)
    return folder.name


def remove_replay_buffers_except(run_dir: Path, keep: str) -> None:
    """Deletes the saved replay buffers of ``run_dir`` other than ``keep`` (older ones, or a crash's)."""
    for folder in (Path(run_dir) / "replay_buffer").iterdir():
        if folder.name == keep:
            continue
        if folder.is_dir():
            shutil.rmtree(folder)
        else:
            folder.unlink()


def load_replay_buffer(cfg, run_dir: Path, checkpoint: dict) -> ReplayBuffer:
    """The replay buffer saved with ``checkpoint`` (a ``run_dir/checkpoint.pt`` of the recipe)."""
    folder = checkpoint.get("replay_buffer")
    if folder is None:
        raise ValueError(f"the checkpoint of {run_dir} names no replay buffer: it was written before checkpoints "
                         "named their replay folder, so the run can be neither resumed nor exported.")
    replay_buffer = make_replay_buffer(cfg)
    replay_buffer.loads(Path(run_dir) / "replay_buffer" / folder)
    return replay_buffer


# -- PEBBLE's unsupervised pre-training ----------------------------------------------
class StateEntropyReward:
    """PEBBLE's intrinsic reward: the distance from s_t to its k-th nearest stored state.

    Normalised by the running std of all the distances computed so far (PEBBLE's
    ``s_ent_stats``), so its scale stays stable while the buffer grows.
    """

    def __init__(self, k: int = 5, chunk: int = 10_000):
        self.k = k
        self.chunk = chunk
        self.count, self.mean, self.m2 = 0, 0.0, 0.0

    @torch.no_grad()
    def __call__(self, observation: torch.Tensor, all_observations: torch.Tensor) -> torch.Tensor:
        """Intrinsic rewards ``[B, 1]`` of ``observation`` ``[B, D]`` against the buffer ``[M, D]``."""
        # The k+1-th smallest distance: the state itself is in the buffer at distance 0.
        nearest = torch.cat(
            [torch.cdist(observation, part).topk(self.k + 1, dim=1, largest=False).values
             for part in all_observations.split(self.chunk)],
            dim=1,
        )
        distance = nearest.topk(self.k + 1, dim=1, largest=False).values[:, -1]
        self._update(distance)
        std = math.sqrt(self.m2 / self.count) if self.count > 1 else 1.0
        return (distance / max(std, 1e-8)).unsqueeze(-1)

    def _update(self, x: torch.Tensor) -> None:
        # Chan et al.'s parallel update of the running mean and sum of squared deviations.
        n, mean, m2 = x.numel(), x.mean().item(), ((x - x.mean()) ** 2).sum().item()
        delta, total = mean - self.mean, self.count + n
        self.mean += delta * n / total
        self.m2 += m2 + delta**2 * self.count * n / total
        self.count = total

    def state_dict(self) -> dict:
        return {"count": self.count, "mean": self.mean, "m2": self.m2}

    def load_state_dict(self, state: dict) -> None:
        self.count, self.mean, self.m2 = state["count"], state["mean"], state["m2"]


# -- reward learning ---------------------------------------------------------------
def make_reward_learning(obs_dim: int, act_dim: int, cfg, seed: int):
    """The ensemble, its loss (the PEBBLE loss for ``method=pebble``) and its optimiser."""
    rcfg = cfg.reward
    ensemble = RewardModelEnsemble(
        obs_dim, act_dim, num_members=rcfg.num_members, num_cells=rcfg.num_cells, depth=rcfg.depth, seed=seed
    )
    annotated = cfg.method == "annopref"
    loss = AnnotatedPreferenceLoss(
        ensemble,
        annotation_coef=rcfg.annotation_coef if annotated else 0.0,
        structural_coef=rcfg.structural_coef if annotated else 0.0,
        smoothgrad_samples=rcfg.smoothgrad_samples,
        smoothgrad_noise=rcfg.smoothgrad_noise,
        label_smoothing=rcfg.label_smoothing,
        saliency=rcfg.saliency,
        logits=rcfg.logits,
        explanation=rcfg.explanation,
        structural_scope=rcfg.structural_scope,
        generator=torch.Generator().manual_seed(seed + 1),
    )
    optimizer = make_reward_optimizer(loss, lr=rcfg.lr, betas=tuple(rcfg.betas), weight_decay=rcfg.weight_decay)
    return ensemble, loss, optimizer


def make_explanation_oracle(cfg, obs_dim: int, act_dim: int, seed: int):
    """The simulated explainer of ``method=annopref``: a callable on labelled queries, or None.

    ``feedback.oracle``: ``auto`` (``ig`` when ``feedback.expert_path`` is set, else
    ``ground_truth``), ``ground_truth``, ``ig``, ``random`` (ground-truth counts at
    random steps: the random-marks control) or ``none``.
    """
    fcfg = cfg.feedback
    kind = fcfg.oracle
    if cfg.method != "annopref" or kind == "none":
        return None
    if kind == "auto":
        kind = "ig" if fcfg.expert_path else "ground_truth"
    restrictions = MarkRestrictions(
        fraction=fcfg.marks.fraction, max_marks=fcfg.marks.max_marks, num_spans=fcfg.marks.num_spans,
        miss_prob=fcfg.marks.miss_prob, stray_prob=fcfg.marks.stray_prob,
    )
    if kind == "ig":
        if not fcfg.expert_path:
            raise ValueError("feedback.oracle=ig needs feedback.expert_path (train one with recipes/train_expert.py).")
        critic = load_expert_critic(fcfg.expert_path, observation_dim=obs_dim, action_dim=act_dim, env_name=cfg.env.name)
        return IntegratedGradientsOracle(critic, restrictions, seed=seed)
    if kind in ("ground_truth", "random"):
        oracle = GroundTruthOracle(restrictions, seed=seed)
        if kind == "random":
            return nn.Sequential(oracle, RandomMarks(seed=seed + 1))
        return oracle
    raise ValueError(f"feedback.oracle must be auto, ground_truth, ig, random or none; got {kind!r}.")


def make_teacher(cfg, run_dir, preference_buffer: PreferenceBuffer):
    """A B-Pref :class:`~torchrl_annopref.ScriptedTeacher` by preset name, or, for
    ``feedback.teacher=human``, a :class:`~torchrl_annopref.human.HumanTeacher` serving
    ``run_dir`` to ``python -m torchrl_annopref.human RUN_DIR``; its labels go into
    ``preference_buffer`` in the same transaction that takes them off the queue."""
    fcfg = cfg.feedback
    if fcfg.teacher == "human":
        return HumanTeacher(
            run_dir, env_name=cfg.env.name, wait=fcfg.human.wait, timeout=fcfg.human.timeout,
            min_labels=fcfg.human.min_labels, poll_interval=fcfg.human.poll_interval, buffer=preference_buffer,
        )
    return ScriptedTeacher.from_preset(fcfg.teacher, seed=cfg.seed)


class FeedbackHook:
    """One PEBBLE feedback round, called by the collection loop at an episode end.

    Asks ``per_round`` queries (uniform in the first round, ``selection`` after),
    labels them with the B-Pref teacher (and the explanation oracle), stores
    them in the durable :class:`~torchrl_annopref.PreferenceBuffer`, retrains
    the reward model and relabels the whole replay buffer. With a
    :class:`~torchrl_annopref.human.HumanTeacher` the queries are published to
    the labelling app and the labels that have arrived (from this round or
    earlier ones) are stored by the teacher itself; a round without any label
    yet leaves the reward model as it is.

    Crash safety: the preference buffer is written before the reward model
    trains. If a run dies after that write and before its next checkpoint, the
    buffer holds more labels than the checkpoint counted; the resumed run's
    next round then uses those stored labels instead of asking again.
    """

    def __init__(self, cfg, episodes: TrajectoryBuffer, ensemble, loss, optimizer, preference_buffer: PreferenceBuffer,
                 teacher: ScriptedTeacher | HumanTeacher, oracle, reward_transform: RewardModelTransform, episode_steps: int, seed: int):
        self.cfg = cfg.feedback
        self.reward_cfg = cfg.reward
        self.episodes = episodes
        self.ensemble, self.loss, self.optimizer = ensemble, loss, optimizer
        self.preference_buffer = preference_buffer
        self.teacher, self.oracle = teacher, oracle
        self.human = isinstance(teacher, HumanTeacher)  # labels and thresholds live in the app's queue
        self.reward_transform = reward_transform
        self.episode_steps = episode_steps
        self.generator = torch.Generator().manual_seed(seed)  # minibatch order of reward training
        self.rounds = 0
        self.queries_asked = 0
        self.labels_counted = 0  # labels in the preference buffer at the last round
        self.stop_after_labels = None  # test hook: raise once this many labels are stored

    @property
    def done(self) -> bool:
        return self.queries_asked >= self.cfg.max

    def __call__(self, replay_buffer: ReplayBuffer) -> dict[str, float]:
        stored_unseen = len(self.preference_buffer) - self.labels_counted
        if stored_unseen > 0:
            # Labels written by a run that died before checkpointing this round: use them.
            asked = stored_unseen
        else:
            asked = min(self.cfg.per_round, self.cfg.max - self.queries_asked)
            if not self.human:
                self.teacher.update_thresholds(
                    self.episodes.mean_episode_return(last=10), self.cfg.segment_length, self.episode_steps
                )
            method = self.cfg.first_selection if self.rounds == 0 else self.cfg.selection
            queries = sample_queries(self.episodes, self.ensemble, asked, method, large_batch=self.cfg.large_batch)
            labelled = self.teacher(queries)
            if self.oracle is not None:
                labelled = self.oracle(labelled)
            if labelled.batch_size[0] and not self.human:
                self.preference_buffer.extend(labelled)
        self.queries_asked += asked
        self.labels_counted = len(self.preference_buffer)
        self.rounds += 1
        if self.stop_after_labels is not None and self.labels_counted >= self.stop_after_labels:
            raise StopRun(f"stop_after.labels={self.stop_after_labels} reached")
        metrics = {"feedback/labels": self.labels_counted, "feedback/queries": self.queries_asked,
                   "feedback/annotated": self.preference_buffer.num_annotated, "feedback/rounds": self.rounds}
        if not len(self.preference_buffer):
            return metrics  # a human teacher that has not answered yet
        history = train_reward_model(
            self.loss, self.preference_buffer, self.optimizer, batch_size=self.reward_cfg.batch_size,
            max_epochs=self.reward_cfg.max_epochs, target_accuracy=self.reward_cfg.target_accuracy,
            generator=self.generator,
        )
        self.reward_transform.relabel_replay_buffer(replay_buffer)
        metrics.update({f"reward/{k}": v for k, v in history[-1].items()})
        return metrics

    def state_dict(self) -> dict:
        return {
            "rounds": self.rounds, "queries_asked": self.queries_asked, "labels_counted": self.labels_counted,
            "generator": self.generator.get_state(), "teacher": None if self.human else self.teacher.state(),
            "episodes": self.episodes.state(), "ensemble": self.ensemble.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "loss_generator": self.loss.generator.get_state(),
            "oracle": _oracle_generators(self.oracle),
        }

    def load_state_dict(self, state: dict) -> None:
        self.rounds, self.queries_asked, self.labels_counted = state["rounds"], state["queries_asked"], state["labels_counted"]
        self.generator.set_state(state["generator"])
        if not self.human:
            self.teacher.load_state(state["teacher"])
        self.episodes.load_state(state["episodes"])
        self.ensemble.load_state_dict(state["ensemble"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.loss.generator.set_state(state["loss_generator"])
        for gen, gen_state in zip(_oracle_parts(self.oracle), state["oracle"]):
            gen.generator.set_state(gen_state)


def _oracle_parts(oracle) -> list:
    if oracle is None:
        return []
    return list(oracle) if isinstance(oracle, nn.Sequential) else [oracle]


def _oracle_generators(oracle) -> list:
    return [part.generator.get_state() for part in _oracle_parts(oracle)]


class StopRun(RuntimeError):
    """Raised by the ``stop_after`` test hooks to simulate a crash."""


# -- evaluation --------------------------------------------------------------------
class UniformRandomPolicy:
    """Uniform actions in the env's bounds from its own generator (the global RNG stays untouched)."""

    def __init__(self, action_spec, seed: int):
        self.low, self.high = action_spec.space.low, action_spec.space.high
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        u = torch.rand(self.low.shape, generator=self.generator, dtype=self.low.dtype)
        return td.set("action", self.low + (self.high - self.low) * u)


def random_policy_return(env_cfg, num_episodes: int, max_steps: int, seed: int) -> float:
    """The true return of a uniformly random policy, on its own env seeded like the eval env.

    The reference a run's ``eval/return`` is read against; its own env and generator
    leave the run's envs and the global torch RNG as they would be without it.
    """
    env = make_env(env_cfg, env_cfg.eval_seed)
    try:
        return evaluate(env, UniformRandomPolicy(env.action_spec, seed), num_episodes, max_steps)["eval/return"]
    finally:
        env.close()


@torch.no_grad()
def evaluate(env: EnvBase, actor, num_episodes: int, max_steps: int, ensemble=None) -> dict[str, float]:
    """Mean true return of the deterministic policy over ``num_episodes`` (and learned return)."""
    returns, learned = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(num_episodes):
            rollout = env.rollout(max_steps, actor, break_when_any_done=True)
            returns.append(rollout["next", "reward"].sum().item())
            if ensemble is not None:
                learned.append(ensemble.member_rewards(rollout["observation"], rollout["action"]).mean(0).sum().item())
    out = {"eval/return": sum(returns) / len(returns)}
    if learned:
        out["eval/learned_return"] = sum(learned) / len(learned)
    return out
