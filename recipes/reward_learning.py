"""The recipe's reward learning from its config: ensemble, loss, teacher, explanation oracle, feedback rounds."""

from __future__ import annotations

import ctypes
from pathlib import Path

import torch

from torchrl_annopref import (
    AnnotatedPreferenceLoss,
    MarkRestrictions,
    PreferenceBuffer,
    PreferenceFeedback,
    RewardModelEnsemble,
    ScriptedTeacher,
    TrajectoryBuffer,
    make_reward_optimizer,
)
from torchrl_annopref.human import HumanTeacher
from torchrl_annopref.seeding import spawn_seeds
from torchrl_annopref.teachers import ORACLES as ORACLE_KINDS
from torchrl_annopref.teachers import MarkProposer, load_expert_critic, make_explanation_oracle

#: ``method``: the recipe's methods, in the order results list them.
METHODS = ("annopref", "pebble", "sac")
#: ``feedback.oracle``: who marks the steps of a scripted teacher's labels (make_oracle).
ORACLES = ("auto", *ORACLE_KINDS)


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


def make_reward_learning(obs_dim: int, act_dim: int, cfg, seed: int, device=None):
    """The ensemble (on ``device``, default the CPU), its loss (at ``cfg.reward``'s coefficients:
    ``method=pebble``'s config group sets them to 0, the PEBBLE loss) and its optimiser; their random
    streams are children of ``seed``, drawn on the CPU (the same initial ensemble and SmoothGrad noise
    on every device)."""
    rcfg = cfg.reward
    seeds = spawn_seeds(seed, "reward_model", "reward_loss")
    ensemble = RewardModelEnsemble(
        obs_dim,
        act_dim,
        num_members=rcfg.num_members,
        num_cells=rcfg.num_cells,
        depth=rcfg.depth,
        seed=seeds["reward_model"],
    ).to(device)
    loss = AnnotatedPreferenceLoss(
        ensemble,
        annotation_coef=rcfg.annotation_coef,
        structural_coef=rcfg.structural_coef,
        smoothgrad_samples=rcfg.smoothgrad_samples,
        smoothgrad_noise=rcfg.smoothgrad_noise,
        label_smoothing=rcfg.label_smoothing,
        saliency=rcfg.saliency,
        logits=rcfg.logits,
        explanation=rcfg.explanation,
        structural_scope=rcfg.structural_scope,
        generator=torch.Generator().manual_seed(seeds["reward_loss"]),
    )
    optimizer = make_reward_optimizer(loss, lr=rcfg.lr, betas=tuple(rcfg.betas), weight_decay=rcfg.weight_decay)
    return ensemble, loss, optimizer


def make_oracle(cfg, obs_dim: int, act_dim: int, seed: int, device=None):
    """The simulated explainer: a callable on labelled queries, or None for ``feedback.oracle=none``
    (what ``method=pebble``'s config group sets).

    ``feedback.oracle``: ``auto`` (``ig`` when ``feedback.expert_path`` is set, else
    ``ground_truth``), or one of :func:`~torchrl_annopref.teachers.make_explanation_oracle`'s
    kinds, with ``feedback.marks`` as its restrictions. Its random streams are children of ``seed``;
    the IG oracle's expert critic is put on ``device``, where the queries are (default: the CPU).
    """
    fcfg = cfg.feedback
    kind = fcfg.oracle
    if kind == "auto":
        kind = "ig" if fcfg.expert_path else "ground_truth"
    restrictions = MarkRestrictions(
        fraction=fcfg.marks.fraction,
        max_marks=fcfg.marks.max_marks,
        num_spans=fcfg.marks.num_spans,
        miss_prob=fcfg.marks.miss_prob,
        stray_prob=fcfg.marks.stray_prob,
    )
    seeds = spawn_seeds(seed, "oracle", "random_marks")
    return build_oracle(
        kind,
        restrictions,
        seed=seeds["oracle"],
        random_marks_seed=seeds["random_marks"],
        expert_path=fcfg.expert_path,
        obs_dim=obs_dim,
        act_dim=act_dim,
        env_name=cfg.env.name,
        device=device,
    )


def build_oracle(
    kind: str,
    restrictions: MarkRestrictions,
    *,
    seed: int,
    random_marks_seed: int,
    expert_path,
    obs_dim: int,
    act_dim: int,
    env_name: str,
    device=None,
):
    """The explainer of ``kind`` (one of :data:`~torchrl_annopref.teachers.ORACLES`), or None for ``"none"``:
    :func:`~torchrl_annopref.teachers.make_explanation_oracle` with, for ``"ig"``, the expert critic
    loaded from ``expert_path`` (checked against the dims and ``env_name``) onto ``device``. The one
    oracle factory of the recipe (:func:`make_oracle`) and the reward benchmark."""
    critic = None
    if kind == "ig":
        if not expert_path:
            raise ValueError("feedback.oracle=ig needs feedback.expert_path (train one with recipes/train_expert.py).")
        critic = load_expert_critic(expert_path, observation_dim=obs_dim, action_dim=act_dim, env_name=env_name).to(
            device
        )
    return make_explanation_oracle(kind, restrictions, seed=seed, random_marks_seed=random_marks_seed, critic=critic)


def make_teacher(cfg, run_dir, preference_buffer: PreferenceBuffer, seed: int, reward_model=None):
    """A B-Pref :class:`~torchrl_annopref.ScriptedTeacher` by preset name, or, for
    ``feedback.teacher=human``, a :class:`~torchrl_annopref.human.HumanTeacher` serving
    ``run_dir`` to ``python -m torchrl_annopref.human RUN_DIR``; its labels go into
    ``preference_buffer`` in the same transaction that takes them off the queue. With
    ``feedback.human.propose_marks``, ``reward_model`` proposes each query's marks from round 1 on
    (as many as ``feedback.marks`` give: fraction, ``max_marks``, ``num_spans``)."""
    fcfg = cfg.feedback
    if fcfg.teacher == "human":
        proposer = None
        if fcfg.human.propose_marks:
            marks = fcfg.marks
            proposer = MarkProposer(
                reward_model,
                MarkRestrictions(fraction=marks.fraction, max_marks=marks.max_marks, num_spans=marks.num_spans),
            )
        return HumanTeacher(
            run_dir,
            env_name=cfg.env.name,
            wait=fcfg.human.wait,
            timeout=fcfg.human.timeout,
            min_labels=fcfg.human.min_labels,
            poll_interval=fcfg.human.poll_interval,
            buffer=preference_buffer,
            proposer=proposer,
        )
    return ScriptedTeacher.from_preset(fcfg.teacher, seed=seed)


def make_feedback(
    cfg,
    run_dir,
    loss: AnnotatedPreferenceLoss,
    optimizer,
    replay_buffer,
    reward_transform,
    episode_steps: int,
    obs_dim: int,
    act_dim: int,
) -> PreferenceFeedback:
    """PEBBLE's feedback rounds as ``cfg.feedback`` sets them: a :class:`~torchrl_annopref.PreferenceFeedback`.

    The pool, the teacher, the oracle and the component draw from children of ``cfg.seed``. The pool
    keeps its episodes on the reward model's device (where the collector's batches are; a resumed
    run's are moved there too), the labels stay on the CPU. The first round is due after the seed and
    state-entropy steps; the labels are kept in
    ``run_dir/preferences``; ``feedback.teacher=human`` serves the queries to the labelling app,
    whose clips need the physics states the pool then keeps, and whose people mark steps themselves.
    """
    fcfg, human = cfg.feedback, cfg.feedback.teacher == "human"
    seeds = spawn_seeds(cfg.seed, "query_pool", "teacher", "explanations", "feedback")
    preferences = PreferenceBuffer(fcfg.max, path=Path(run_dir) / "preferences")
    device = loss.reward_model.device
    pool = TrajectoryBuffer(
        fcfg.max_episodes,
        fcfg.segment_length,
        reward_key=("next", "env_reward"),
        seed=seeds["query_pool"],
        extra_keys=["physics"] if human else (),
        device=device,
    )
    return PreferenceFeedback(
        pool,
        loss,
        preferences,
        make_teacher(cfg, run_dir, preferences, seeds["teacher"], loss.reward_model),
        oracle=None if human else make_oracle(cfg, obs_dim, act_dim, seeds["explanations"], device),
        optimizer=optimizer,
        replay_buffer=replay_buffer,
        reward_transform=reward_transform,
        start_frames=cfg.collector.init_random_frames + cfg.collector.unsup_frames,
        every=fcfg.every,
        max_queries=fcfg.max,
        per_round=fcfg.per_round,
        selection=fcfg.selection,
        first_selection=fcfg.first_selection,
        large_batch=fcfg.large_batch,
        max_episode_steps=episode_steps,
        batch_size=cfg.reward.batch_size,
        max_epochs=cfg.reward.max_epochs,
        target_accuracy=cfg.reward.target_accuracy,
        seed=seeds["feedback"],
    )
