"""Annotated PEBBLE on TorchRL SAC: ``python recipes/sac_annopref.py [method=annopref|pebble|sac] [preset=quick]``.

One loop for the three methods; the method only switches pieces on and off:

- ``sac``: SAC on the true reward (an upper reference).
- ``pebble``: random seed steps, state-entropy pre-training, then SAC on a reward
  learnt from B-Pref teacher preferences, the replay buffer relabelled after
  every reward update and the critic reset after pre-training.
- ``annopref``: PEBBLE whose teacher also marks the steps that mattered, and whose
  reward loss adds the annotation and structural terms.

The loop is TorchRL's: a ``Collector`` over the training env (whose outermost
transform writes the learned reward), a replay buffer, SAC updates; the feedback
rounds are the library's ``PreferenceFeedback``. ``TrainingRun`` holds one run's pieces and
names its steps. Feedback rounds, evaluations and
checkpoints happen at episode ends, so a resumed run starts at an episode boundary, as
the killed one was (its env is seeded anew, so the episodes after it are not the
killed run's). The config is checked before anything is built (``config_schema.py``);
``resume=true`` continues the run in ``run_dir`` (``auto``: if it holds one); without it a
``run_dir`` that holds a run is refused, so no run adopts another's labels.
The builders live beside this file: ``envs.py`` (environments, evaluation),
``sac_agent.py`` (SAC), ``reward_learning.py`` (reward model, teachers, feedback),
``checkpoint.py`` (replay buffer, checkpoints), ``metrics.py`` (CSV and wandb).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import hydra
import torch
import tqdm
from omegaconf import DictConfig, OmegaConf
from torchrl._utils import logger as torchrl_logger
from torchrl.collectors import Collector

from recipes.checkpoint import REPLAY_KEYS, Checkpointer, StopRun, make_replay_buffer
from recipes.config_schema import check_run_dir, resolve_device, validate_config
from recipes.envs import env_dims, evaluate, make_env, random_policy_return
from recipes.metrics import MetricsLog
from recipes.reward_learning import keep_freed_memory, make_feedback, make_reward_learning
from recipes.sac_agent import SACAgent
from torchrl_annopref import ResetCritic, RewardModelTransform, StateEntropyReward
from torchrl_annopref.evaluation import NoHeldOutWindow, held_out_pairs, recent_transitions, reward_quality
from torchrl_annopref.seeding import spawn_seeds


def run(cfg: DictConfig) -> dict:
    """Trains one run; returns its final counters and last evaluation."""
    return TrainingRun(cfg).train()


class TrainingRun:
    """One run of the recipe: built from its config (checked first), then trained batch by batch.

    Building writes the run's resolved config beside its metrics, builds the envs, the agent, the replay buffer
    and (for a learned reward) the feedback round, and restores a checkpoint when resuming. :meth:`train` runs
    the Collector loop; feedback rounds, evaluations and checkpoints happen between episodes
    (:meth:`between_episodes`).
    """

    def __init__(self, cfg: DictConfig):
        self.cfg = cfg
        self.episode_steps = validate_config(cfg)  # before anything is built or written
        self.resume = check_run_dir(cfg)
        self.learned = cfg.method != "sac"
        self.run_dir = Path(cfg.run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        # The run's resolved config beside its metrics, so analysis needs nothing else (recipes/analyze.py).
        (self.run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
        self.checkpointer = Checkpointer(self.run_dir)
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        if cfg.keep_freed_memory:
            keep_freed_memory()
        torch.manual_seed(cfg.seed)
        self.device = resolve_device(cfg.device)
        self._build_envs()
        # Agent, replay buffer, and the PEBBLE pieces, all on the run's device.
        self.agent = SACAgent(  # one env's action spec, also for a batched env
            self.obs_dim, self.act_dim, self.env.action_spec_unbatched, cfg, self.device
        )
        self.replay_buffer = make_replay_buffer(cfg, self.device)
        self.entropy_reward = StateEntropyReward(self.replay_buffer, k=cfg.pebble.knn_k).to(self.device)
        self.feedback = self._build_feedback() if self.learned else None
        self.quality_seed = spawn_seeds(cfg.seed, "reward_quality")["reward_quality"]
        self.state = self._start_state()
        self.start_step = self.state["step"]  # where this process's share of the run begins
        self.last_eval: dict = {}

    def _build_envs(self) -> None:
        """The training env, which carries the learned reward, and the eval env, which has only the true one."""
        cfg = self.cfg
        self.obs_dim, self.act_dim = env_dims(cfg.env)
        self.ensemble = self.loss_reward = self.optim_reward = None
        if self.learned:
            self.ensemble, self.loss_reward, self.optim_reward = make_reward_learning(
                self.obs_dim, self.act_dim, cfg, cfg.seed, self.device
            )
        self.env = make_env(
            cfg.env,
            cfg.env.seed,
            self.ensemble,
            standardize_reward=cfg.reward.standardize,
            record_physics=self.learned and cfg.feedback.teacher == "human",
            num_envs=cfg.env.num_envs,
            device=self.device,
            reward_in_workers=cfg.env.reward_in_workers,
        )
        self.eval_env = make_env(cfg.env, cfg.env.eval_seed, device=self.device)
        self.reward_key = ("next", "env_reward") if self.learned else ("next", "reward")

    def _build_feedback(self):
        """The feedback round and its callbacks: worker sync, PEBBLE's critic reset, the reward-quality metrics."""
        cfg, env = self.cfg, self.env
        # With the reward in the workers, this process relabels through a transform of its own, whose
        # state reaches the workers' copies after every round (and after a checkpoint is loaded).
        self.reward_transform = (
            RewardModelTransform(self.ensemble, standardize=cfg.reward.standardize)
            if cfg.env.reward_in_workers
            else env.transform[-1]
        )
        feedback = make_feedback(
            cfg,
            self.run_dir,
            self.loss_reward,
            self.optim_reward,
            self.replay_buffer,
            self.reward_transform,
            self.episode_steps,
            self.obs_dim,
            self.act_dim,
        )
        if cfg.env.reward_in_workers:
            feedback.register_callback("round_end", lambda fb, metrics: self.reward_transform.sync_workers(env))
        feedback.register_callback("round_end", ResetCritic(self.agent.loss, self.agent.optimizer))  # after round 1
        feedback.register_callback("round_end", lambda fb, metrics: metrics.update(self.measure_reward()))
        if cfg.stop_after.labels is not None:
            feedback.register_callback("labelled", stop_after_labels(cfg.stop_after.labels))
        return feedback

    def _start_state(self) -> dict:
        """The loop's counters: a fresh run's, or the checkpoint's when resuming; with the random policy's return."""
        cfg = self.cfg
        state = {"step": 0, "next_eval": cfg.eval.every, "next_checkpoint": cfg.checkpoint.every, "random_return": None}
        if self.resume:
            state = self.checkpointer.load(cfg, self.agent, self.entropy_reward, self.feedback, self.replay_buffer)
            if self.learned and cfg.env.reward_in_workers:
                self.reward_transform.sync_workers(self.env)
            if self.feedback is not None:  # every env starts anew: steps of episodes cut by the checkpoint end there
                self.feedback.query_pool.drop_running_episodes()
            torchrl_logger.info(f"resumed {self.run_dir} at step {state['step']}")
        if state["random_return"] is None:
            seed = spawn_seeds(cfg.seed, "random_policy")["random_policy"]
            state["random_return"] = random_policy_return(cfg.env, cfg.eval.episodes, self.episode_steps, seed)
        torchrl_logger.info(
            f"a uniformly random policy's true return: {state['random_return']:.1f} "
            f"({cfg.eval.episodes} episodes, the reference for eval/return)"
        )
        return state

    def measure_reward(self) -> dict:
        """``reward_quality/*``: the learned reward against the true one on the agent's recent data (one host read)."""
        return measure_reward_quality(
            self.cfg.eval.reward_quality, self.ensemble, self.replay_buffer, self.feedback, self.quality_seed
        )

    def save_checkpoint(self) -> None:
        self.checkpointer.save(self.state, self.agent, self.entropy_reward, self.feedback, self.replay_buffer)

    def between_episodes(self, step: int) -> dict:
        """Feedback round, evaluation and checkpoint, each when due: they happen at episode ends."""
        cfg, state, metrics = self.cfg, self.state, {}
        if self.feedback is not None and self.feedback.round_due:
            self.save_checkpoint()  # a crash during the round resumes here, with its labels kept
            metrics.update(self.feedback.run_round())
            state["next_checkpoint"] = step  # checkpoint the finished round now
        if step >= state["next_eval"] or step >= cfg.collector.total_frames:
            self.last_eval = evaluate(
                self.eval_env, self.agent.actor, cfg.eval.episodes, self.episode_steps, self.ensemble, cfg.env.score_max
            )
            metrics.update(self.last_eval)
            if self.learned:
                metrics.update(self.measure_reward())
            state["next_eval"] = step + cfg.eval.every
        if step >= state["next_checkpoint"]:
            state["next_checkpoint"] = step + cfg.checkpoint.every
            self.save_checkpoint()
        return metrics

    def _collector(self) -> Collector:
        """TorchRL's Collector over the training env, for the frames the run has left."""
        cfg, step = self.cfg, self.state["step"]
        return Collector(
            self.env,
            self.agent.act,
            frames_per_batch=cfg.collector.frames_per_batch,
            total_frames=cfg.collector.total_frames - step,
            init_random_frames=max(0, cfg.collector.init_random_frames - step),
            trust_policy=True,
            track_traj_ids=False,
            device=self.env.device,  # None for a CPU env (envs.torchrl_device): no per-step casts to the same device
        )

    def train(self) -> dict:
        """Collects, stores and updates until ``collector.total_frames``; returns :meth:`finish`'s summary."""
        cfg, state = self.cfg, self.state
        total_frames, init_frames, stop_frames = (
            cfg.collector.total_frames,
            cfg.collector.init_random_frames,
            cfg.stop_after.frames,
        )
        log = MetricsLog(cfg, self.run_dir, self.resume)
        collector = self._collector()
        updates_per_batch = int(cfg.collector.frames_per_batch * cfg.optim.utd_ratio)
        pbar = tqdm.tqdm(total=total_frames, initial=state["step"], disable=not cfg.logger.progress_bar)
        episode = EpisodeReturns(self.reward_key)
        episode_end = EpisodeEnds(cfg.env, self.episode_steps)
        start_time = time.time()
        next_log, out = state["step"] + cfg.logger.log_every, None
        metrics = self.between_episodes(state["step"]) if self.resume else {}  # a checkpoint is at an episode end

        for batch in collector:  # [T] for one env, [num_envs, T] for a batched one
            self.replay_buffer.extend(batch.select(*REPLAY_KEYS, strict=False).reshape(-1))
            if self.feedback is not None:
                self.feedback.extend(batch)
            state["step"] = step = state["step"] + batch.numel()
            pbar.update(batch.numel())
            episode.add(batch)
            if episode_end(batch, step) or step >= total_frames:
                metrics.update(self.between_episodes(step))
            if step >= init_frames:
                out = self.update(updates_per_batch)
            if step >= next_log or "eval/return" in metrics or "feedback/labels" in metrics:
                elapsed = time.time() - start_time
                rates = {"fps": (step - self.start_step) / elapsed, "time": elapsed}
                log(step, {**metrics, **episode.read(), **loss_metrics(out), **rates})
                metrics, next_log = {}, step + cfg.logger.log_every
            if stop_frames is not None and step >= stop_frames:
                raise StopRun(f"stop_after.frames={stop_frames} reached")
        collector.shutdown(close_env=False)
        pbar.close()
        return self.finish()

    def update(self, updates: int):
        """``updates`` SAC updates, on the state-entropy reward until the first learned one, then on that; returns
        the last update's losses."""
        out = None
        for _ in range(updates):
            sample = self.replay_buffer.sample()
            pretraining = self.learned and self.feedback.reward_updates == 0
            out = self.agent.update(self.entropy_reward(sample) if pretraining else sample)
        return out

    def finish(self) -> dict:
        """Stores the last answers and checkpoint, closes the envs; returns the run's counters and last evaluation."""
        if self.feedback is not None:  # people's answers since the last round are stored; the app asks no more
            self.feedback.finish()
        self.save_checkpoint()
        self.env.close(raise_if_closed=False)  # a batched env's workers may be shut down with the collector
        self.eval_env.close()
        summary = {
            "step": self.state["step"],
            "start_step": self.start_step,
            **self.last_eval,
            "random/return": self.state["random_return"],
        }
        if self.feedback is not None:
            feedback = self.feedback
            summary.update(labels=feedback.labels_counted, queries=feedback.queries_asked, rounds=feedback.rounds)
        torchrl_logger.info(f"done: {summary}")
        return summary


class EpisodeReturns:
    """The true and learned returns of the training episodes, summed on the batches' device.

    :meth:`add` takes every collector batch and reads nothing back to the host; :meth:`read`
    (at log time) gives the mean returns of the episodes finished since the last read.
    """

    def __init__(self, reward_key):
        self.reward_key = reward_key
        self.running = self.finished = None  # [2, num_envs] returns so far; [3] sums (true, learned, count)

    def add(self, batch) -> None:
        """Adds a batch ``[T]`` (one env) or ``[num_envs, T]`` with the reward key, ``("next", "reward")`` and
        ``("next", "done")``, each ``[*batch, 1]``; episodes may end anywhere in it."""
        steps = torch.stack([batch[self.reward_key], batch["next", "reward"]]).reshape(2, -1, batch.shape[-1])
        done = batch["next", "done"].reshape(-1, batch.shape[-1])
        if self.running is None:
            self.running = steps.new_zeros(steps.shape[:2])
            self.finished = steps.new_zeros(3)
        for t in range(steps.shape[-1]):
            self.running += steps[..., t]
            ended = done[:, t]
            self.finished[:2] += (self.running * ended).sum(-1)
            self.finished[2] += ended.sum()
            self.running *= ~ended

    def read(self) -> dict:
        """``train/return`` and ``train/learned_return``: means over the episodes finished since the last read."""
        if self.finished is None:
            return {}
        true, learned, count = self.finished.tolist()  # the one host read, at log time
        self.finished.zero_()
        return {"train/return": true / count, "train/learned_return": learned / count} if count else {}


class EpisodeEnds:
    """Whether a collector batch ends an episode, read from the device only where it must be.

    dm_control's tasks end at their time limit only, so their episodes end at known step
    counts (all envs of a batched env together, the config's ``frames_per_batch`` dividing the
    episode): the done flag is read once per episode, to check that. gymnasium's may end
    early: its flags are read after every batch, and an episode end is when any env ended one.
    """

    def __init__(self, env_cfg, episode_steps: int):
        self.fixed_length = env_cfg.backend == "dm_control"
        self.frames_per_episode = episode_steps * env_cfg.num_envs

    def __call__(self, batch, step: int) -> bool:
        """Whether ``batch`` (``[T]`` or ``[num_envs, T]``, ``("next", "done")`` ``[*batch, 1]``), which brings
        the run to ``step`` agent steps in all, ends an episode."""
        last = batch["next", "done"][..., -1, :]  # every env's flag at the batch's last step
        if not self.fixed_length:
            return bool(last.any())
        if step % self.frames_per_episode:
            return False
        if not bool(last.all()):
            raise RuntimeError(
                f"an episode did not end at step {step}, where dm_control's time limit ends it: the "
                "env ended one early (a physics error?) and its episodes are off the step count"
            )
        return True


def measure_reward_quality(qcfg, ensemble, replay_buffer, feedback, seed: int) -> dict:
    """:func:`~torchrl_annopref.evaluation.reward_quality` of ``ensemble`` on the replay buffer's last
    ``qcfg.transitions`` transitions and ``qcfg.pairs`` held-out pairs of the query pool (no step of a labelled
    query; drawn anew with ``seed`` at each call, docs/decisions.md), as ``reward_quality/*`` metrics. When
    no window of the query pool is free of labels (a short run, or labels over every window), the correlations
    alone, with ``accuracy`` NaN and ``pairs`` 0: a measure must not end the run."""
    labelled = feedback.preference_buffer
    try:
        queries = held_out_pairs(
            feedback.query_pool, qcfg.pairs, labelled=labelled[:] if len(labelled) else None, seed=seed
        )
    except NoHeldOutWindow as err:
        torchrl_logger.warning(f"reward_quality/accuracy not measured: {err}")
        queries = None
    quality = reward_quality(ensemble, recent_transitions(replay_buffer, qcfg.transitions), queries)
    if queries is None:
        quality.update(accuracy=math.nan, pairs=0)
    return {f"reward_quality/{name}": value for name, value in quality.items()}


def loss_metrics(out) -> dict:
    """The last SAC update's losses and temperature, read at log time only."""
    if out is None:
        return {}
    return {
        "loss/actor": out["loss_actor"].item(),
        "loss/qvalue": out["loss_qvalue"].item(),
        "loss/alpha": out["loss_alpha"].item(),
        "alpha": out["alpha"].item(),
    }


def stop_after_labels(count: int):
    """A test hook: a feedback callback that raises once ``count`` labels are stored, before the reward update."""

    def stop(feedback, metrics):
        if feedback.labels_counted >= count:
            raise StopRun(f"stop_after.labels={count} reached")

    return stop


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
