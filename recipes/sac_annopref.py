"""Annotated PEBBLE on TorchRL SAC: ``python recipes/sac_annopref.py [method=annopref|pebble|sac] [preset=quick]``.

One loop for the three methods; the method only switches pieces on and off:

- ``sac``: SAC on the true reward (an upper reference).
- ``pebble``: random seed steps, state-entropy pre-training, then SAC on a reward
  learnt from B-Pref teacher preferences, the replay buffer relabelled after
  every reward update and the critic reset after pre-training.
- ``annopref``: PEBBLE whose teacher also marks the steps that mattered, and whose
  reward loss adds the annotation and structural terms.

Feedback rounds, evaluations and checkpoints happen at episode ends, so a
resumed run restarts from a fresh episode exactly as the killed one would
have. ``resume=true`` continues the run in ``run_dir``.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import hydra
import torch
import tqdm
from omegaconf import DictConfig, OmegaConf
from torchrl._utils import logger as torchrl_logger

from sac_agent import SACAgent
from utils import (
    METHODS,
    REPLAY_KEYS,
    FeedbackHook,
    StateEntropyReward,
    StopRun,
    env_dims,
    evaluate,
    keep_freed_memory,
    load_replay_buffer,
    make_env,
    make_explanation_oracle,
    make_replay_buffer,
    make_reward_learning,
    make_teacher,
    max_episode_steps,
    random_policy_return,
    remove_replay_buffers_except,
    save_replay_buffer,
)
from torchrl_annopref import PreferenceBuffer, TrajectoryBuffer

CSV_FIELDS = [
    "step", "time", "fps", "train/return", "train/learned_return", "eval/return", "eval/score",
    "eval/learned_return", "loss/actor", "loss/qvalue", "loss/alpha", "alpha", "reward/loss_preference",
    "reward/loss_annotation", "reward/loss_structural", "reward/preference_accuracy", "reward/epoch",
    "feedback/labels", "feedback/queries", "feedback/annotated", "feedback/rounds",
]


class MetricsLog:
    """The run's metrics: one CSV row per record in ``run_dir/metrics.csv``, and wandb when enabled."""

    def __init__(self, cfg: DictConfig, run_dir: Path, resume: bool):
        self.path = run_dir / "metrics.csv"
        if not (resume and self.path.exists()):
            with self.path.open("w", newline="") as f:
                csv.DictWriter(f, CSV_FIELDS).writeheader()
        self.wandb = None
        if cfg.logger.backend == "wandb":
            from torchrl.record.loggers.wandb import WandbLogger

            id_file = run_dir / "wandb_id"
            run_id = id_file.read_text() if resume and id_file.exists() else None
            self.wandb = WandbLogger(
                exp_name=run_dir.as_posix().replace("/", "-"), offline=cfg.logger.mode == "offline",
                save_dir=str(run_dir), project=cfg.logger.project, id=run_id, resume="allow",
                config=OmegaConf.to_container(cfg, resolve=True),
            )
            id_file.write_text(self.wandb.experiment.id)

    def __call__(self, step: int, metrics: dict) -> None:
        row = {k: v for k, v in metrics.items() if k in CSV_FIELDS}
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, CSV_FIELDS).writerow({"step": step, **row})
        if self.wandb is not None:
            for key, value in metrics.items():
                self.wandb.log_scalar(key, value, step=step)


def run(cfg: DictConfig) -> dict:
    """Trains one run; returns its final counters and last evaluation."""
    if cfg.method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {cfg.method!r}.")
    learned = cfg.method != "sac"
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    # The run's resolved config beside its metrics, so analysis needs nothing else (recipes/analyze.py).
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    checkpoint_path = run_dir / "checkpoint.pt"
    resume = bool(cfg.resume) and checkpoint_path.exists()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.keep_freed_memory:
        keep_freed_memory()
    torch.manual_seed(cfg.seed)

    # Environments: the training env carries the learned reward; the eval env only the true one.
    obs_dim, act_dim = env_dims(cfg.env)
    episode_steps = max_episode_steps(cfg.env)
    ensemble = loss_reward = optim_reward = None
    if learned:
        ensemble, loss_reward, optim_reward = make_reward_learning(obs_dim, act_dim, cfg, cfg.seed)
    human = learned and cfg.feedback.teacher == "human"
    env = make_env(cfg.env, cfg.env.seed, ensemble, record_physics=human)
    eval_env = make_env(cfg.env, cfg.env.eval_seed)
    reward_key = ("next", "env_reward") if learned else ("next", "reward")

    # Agent, replay buffer, and the PEBBLE pieces.
    agent = SACAgent(obs_dim, act_dim, env.action_spec, cfg)
    replay_buffer = make_replay_buffer(cfg)
    entropy_reward = StateEntropyReward(k=cfg.pebble.knn_k)
    feedback = None
    if learned:
        episodes = TrajectoryBuffer(
            cfg.feedback.max_episodes, cfg.feedback.segment_length, reward_key=reward_key, seed=cfg.seed,
            extra_keys=["physics"] if human else (),
        )
        preferences = PreferenceBuffer(cfg.feedback.max, path=run_dir / "preferences")
        feedback = FeedbackHook(
            cfg, episodes, ensemble, loss_reward, optim_reward, preferences,
            make_teacher(cfg, run_dir, preferences),
            None if human else make_explanation_oracle(cfg, obs_dim, act_dim, cfg.seed),  # people mark steps
            env.transform[-1], episode_steps, cfg.seed,
        )
        feedback.stop_after_labels = cfg.stop_after.labels
    pretrain_end = cfg.collector.init_random_frames + (cfg.collector.unsup_frames if learned else 0)

    # Counters, restored with everything else on resume.
    state = {"step": 0, "next_feedback": pretrain_end, "next_eval": cfg.eval.every,
             "next_checkpoint": cfg.checkpoint.every, "critic_reset": False, "random_return": None}
    if resume:
        ckpt = torch.load(checkpoint_path, weights_only=False)
        state = ckpt["state"]
        agent.load_state_dict(ckpt["agent"])
        entropy_reward.load_state_dict(ckpt["entropy_reward"])
        replay_buffer = load_replay_buffer(cfg, run_dir, ckpt)
        if feedback is not None:
            feedback.load_state_dict(ckpt["feedback"])
        torch.set_rng_state(ckpt["torch_rng"])
        torchrl_logger.info(f"resumed {run_dir} at step {state['step']}")
    if state.get("random_return") is None:
        state["random_return"] = random_policy_return(cfg.env, cfg.eval.episodes, episode_steps, cfg.seed)
    torchrl_logger.info(f"a uniformly random policy's true return: {state['random_return']:.1f} "
                        f"({cfg.eval.episodes} episodes, the reference for eval/return)")

    saved_replay = ckpt["replay_buffer"] if resume else None  # the replay folder the checkpoint names
    replay_changed = not resume  # since saved_replay was written; an unchanged buffer is not saved again

    def save_checkpoint():
        nonlocal saved_replay, replay_changed
        if replay_changed:
            saved_replay, replay_changed = save_replay_buffer(replay_buffer, run_dir), False
        ckpt = {"state": dict(state), "agent": agent.state_dict(), "entropy_reward": entropy_reward.state_dict(),
                "feedback": None if feedback is None else feedback.state_dict(), "torch_rng": torch.get_rng_state(),
                "replay_buffer": saved_replay}
        torch.save(ckpt, checkpoint_path.with_suffix(".tmp"))
        checkpoint_path.with_suffix(".tmp").replace(checkpoint_path)  # atomic: commits it with its replay folder
        remove_replay_buffers_except(run_dir, saved_replay)

    log = MetricsLog(cfg, run_dir, resume)
    pbar = tqdm.tqdm(total=cfg.collector.total_frames, initial=state["step"], disable=not cfg.logger.progress_bar)
    td = env.reset()
    episode_return = episode_learned = 0.0
    metrics: dict = {}
    last_eval: dict = {}
    start_time, start_step, next_log = time.time(), state["step"], state["step"] + cfg.logger.log_every
    at_episode_end = resume  # checkpoints are taken at episode ends: a resumed run starts at one
    running_episode = []  # the running episode's transitions, for the query pool
    # Read once: an attribute of a hydra config costs ~10 us, which adds up per env step.
    total_frames, frames_per_batch = cfg.collector.total_frames, cfg.collector.frames_per_batch
    init_random_frames, stop_frames = cfg.collector.init_random_frames, cfg.stop_after.frames
    updates_per_batch = frames_per_batch * cfg.optim.utd_ratio

    while True:
        step = state["step"]
        if at_episode_end:
            # Feedback, evaluation and checkpoints happen between episodes.
            if feedback is not None and not feedback.done and step >= state["next_feedback"]:
                save_checkpoint()  # a crash during the round resumes here, with its labels kept
                metrics.update(feedback(replay_buffer))
                replay_changed = True  # relabelled by the new reward model
                state["next_feedback"] = step + cfg.feedback.every
                if not state["critic_reset"]:
                    agent.reset_critic()  # PEBBLE: the critic learnt on the intrinsic reward is dropped
                    state["critic_reset"] = True
                state["next_checkpoint"] = step  # checkpoint the finished round now
            if step >= state["next_eval"] or step >= total_frames:
                last_eval = evaluate(eval_env, agent.actor, cfg.eval.episodes, episode_steps, ensemble)
                if cfg.env.score_max:
                    last_eval["eval/score"] = last_eval["eval/return"] / cfg.env.score_max
                metrics.update(last_eval)
                state["next_eval"] = step + cfg.eval.every
                pbar.set_postfix(ret=f"{last_eval['eval/return']:.1f}", labels=feedback.labels_counted if feedback else 0)
            if step >= state["next_checkpoint"]:
                state["next_checkpoint"] = step + cfg.checkpoint.every
                save_checkpoint()
        if step >= next_log or "eval/return" in metrics or "feedback/labels" in metrics:
            metrics.update(fps=(step - start_step) / (time.time() - start_time), time=time.time() - start_time)
            log(step, metrics)
            metrics = {}
            next_log = step + cfg.logger.log_every
        if step >= total_frames:
            break

        # Collect frames_per_batch steps: random during the seed steps, then the stochastic policy.
        done = False
        for _ in range(frames_per_batch):
            if state["step"] < init_random_frames:
                td.set("action", env.action_spec.rand())
            else:
                agent.act(td)
            transition, td = env.step_and_maybe_reset(td)
            replay_buffer.add(transition.select(*REPLAY_KEYS, strict=False))
            if feedback is not None:
                running_episode.append(transition.exclude("loc", "scale"))
            state["step"] += 1
            episode_return += transition[reward_key].item()
            episode_learned += transition["next", "reward"].item()
            if transition["next", "done"].item():
                done = True
                metrics.update({"train/return": episode_return, "train/learned_return": episode_learned})
                episode_return = episode_learned = 0.0
        pbar.update(frames_per_batch)
        replay_changed = True
        step = state["step"]
        at_episode_end = done or step >= total_frames
        if at_episode_end and running_episode:
            # Queries are drawn only at episode ends, so the pool gets each episode whole when it ends:
            # the same pool as step-by-step extends, for one stack and one extend per episode.
            feedback.episodes.extend(torch.stack(running_episode))
            running_episode = []

        # SAC updates: on the state-entropy reward during pre-training, then on ("next", "reward").
        if step >= init_random_frames:
            unsupervised = learned and step < pretrain_end
            for _ in range(updates_per_batch):
                sample = replay_buffer.sample()
                if unsupervised:
                    all_obs = replay_buffer.storage[: len(replay_buffer)]["observation"]
                    sample.set(("next", "reward"), entropy_reward(sample["observation"], all_obs))
                out = agent.update(sample)
            metrics.update({"loss/actor": out["loss_actor"].item(), "loss/qvalue": out["loss_qvalue"].item(),
                            "loss/alpha": out["loss_alpha"].item(), "alpha": out["alpha"].item()})
        if stop_frames is not None and step >= stop_frames:
            raise StopRun(f"stop_after.frames={stop_frames} reached")

    pbar.close()
    save_checkpoint()
    env.close()
    eval_env.close()
    summary = {"step": state["step"], "start_step": start_step, **last_eval, "random/return": state["random_return"]}
    if feedback is not None:
        summary.update(labels=feedback.labels_counted, queries=feedback.queries_asked, rounds=feedback.rounds)
    torchrl_logger.info(f"done: {summary}")
    return summary


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
