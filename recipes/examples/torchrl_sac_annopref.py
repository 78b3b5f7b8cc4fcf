"""TorchRL's SAC example made annotated PEBBLE: the lines tagged ``# annopref`` are all it takes.

    python recipes/examples/torchrl_sac_annopref.py env.name=Pendulum-v1 collector.total_frames=20000

The rest has the layout of TorchRL's own SAC example (``sota-implementations/sac``
in TorchRL's repository: ``make_*`` builders, a ``Collector``, ``SACLoss`` with
``SoftUpdate``, a prefetching replay buffer, an update loop and an eval env),
written here in one file. Without the tagged lines it is plain SAC on the true
reward (``tests/test_examples.py`` runs both). With them:

- a reward ensemble goes into the training env as the outermost transform, after
  the eval env was built, so evaluation keeps the true reward;
- before the first feedback round the SAC updates use PEBBLE's state-entropy reward;
- a ``PreferenceFeedback`` takes every collected batch, and
  when a round is due a scripted teacher labels segment pairs, a ground-truth oracle
  marks the steps that mattered, the reward model trains on both, the replay buffer
  is relabelled and (first round) the critic is reset.
"""

from __future__ import annotations

import hydra
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl._utils import logger as torchrl_logger
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, DoubleToFloat, GymEnv, InitTracker, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, group_optimizers

from torchrl_annopref import (AnnotatedPreferenceLoss, GroundTruthOracle, PreferenceBuffer, PreferenceFeedback,  # annopref
                              ResetCritic, RewardModelEnsemble, RewardModelTransform, ScriptedTeacher, StateEntropyReward, TrajectoryBuffer)  # annopref


# -- builders, as in TorchRL's example -------------------------------------------------
def make_environment(cfg):
    """The training env and an eval env with the same transforms, seeded apart."""
    train_env = TransformedEnv(GymEnv(cfg.env.name), Compose(InitTracker(), StepCounter(), DoubleToFloat(), RewardSum()))
    train_env.set_seed(cfg.env.seed)
    eval_env = TransformedEnv(GymEnv(cfg.env.name), train_env.transform.clone())
    eval_env.set_seed(cfg.env.seed + 1)
    return train_env, eval_env


def make_sac_agent(cfg, env):
    """A tanh-normal actor and a Q network, as the example builds them."""
    action_spec = env.action_spec
    activation = {"relu": nn.ReLU, "tanh": nn.Tanh}[cfg.network.activation]
    actor_net = nn.Sequential(
        MLP(num_cells=list(cfg.network.hidden_sizes), out_features=2 * action_spec.shape[-1], activation_class=activation),
        NormalParamExtractor(scale_mapping=f"biased_softplus_{cfg.network.default_policy_scale}",
                             scale_lb=cfg.network.scale_lb),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], spec=action_spec, distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high, "tanh_loc": False},
        default_interaction_type=ExplorationType.RANDOM, return_log_prob=False,
    )
    qvalue = ValueOperator(MLP(num_cells=list(cfg.network.hidden_sizes), out_features=1, activation_class=activation),
                           in_keys=["action", "observation"])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # initialise the lazy layers
        td = env.fake_tensordict()
        actor(td)
        qvalue(td)
    return nn.ModuleList([actor, qvalue])


def make_loss_module(cfg, model):
    loss_module = SACLoss(model[0], model[1], num_qvalue_nets=2, loss_function=cfg.optim.loss_function,
                          delay_actor=False, delay_qvalue=True, alpha_init=cfg.optim.alpha_init)
    loss_module.make_value_estimator(gamma=cfg.optim.gamma)
    return loss_module, SoftUpdate(loss_module, eps=cfg.optim.target_update_polyak)


def make_sac_optimizer(cfg, loss_module):
    def adam(params):
        return torch.optim.Adam(params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay, eps=cfg.optim.adam_eps)

    return group_optimizers(adam(list(loss_module.actor_network_params.flatten_keys().values())),
                            adam(list(loss_module.qvalue_network_params.flatten_keys().values())),
                            torch.optim.Adam([loss_module.log_alpha], lr=cfg.optim.lr))


def make_replay_buffer(cfg):
    return TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.replay_buffer.size), batch_size=cfg.optim.batch_size,
                                  prefetch=cfg.replay_buffer.prefetch)


def make_collector(cfg, env, policy):
    collector = Collector(env, policy, frames_per_batch=cfg.collector.frames_per_batch,
                          total_frames=cfg.collector.total_frames, init_random_frames=cfg.collector.init_random_frames,
                          device=cfg.collector.device)
    collector.set_seed(cfg.env.seed)
    return collector


# -- training ----------------------------------------------------------------------------
def train(cfg) -> dict:
    """Trains; returns every iteration's metrics, the replay buffer and the training env."""
    torch.manual_seed(cfg.env.seed)
    train_env, eval_env = make_environment(cfg)
    ensemble = RewardModelEnsemble(train_env.observation_spec["observation"].shape[-1], train_env.action_spec.shape[-1])  # annopref
    train_env.append_transform(RewardModelTransform(ensemble))  # annopref: ("next", "reward") is learned; eval_env keeps the true one
    check_env_specs(train_env)
    model = make_sac_agent(cfg, train_env)
    loss_module, target_net_updater = make_loss_module(cfg, model)
    optimizer = make_sac_optimizer(cfg, loss_module)
    replay_buffer = make_replay_buffer(cfg)
    collector = make_collector(cfg, train_env, model[0])
    entropy_reward = StateEntropyReward(replay_buffer)  # annopref
    feedback = PreferenceFeedback(TrajectoryBuffer(100, cfg.feedback.segment_length, reward_key=("next", "env_reward"), seed=cfg.env.seed),  # annopref
        AnnotatedPreferenceLoss(ensemble, explanation="contribution", structural_coef=0.0), PreferenceBuffer(cfg.feedback.max, path=cfg.feedback.labels),  # annopref
        ScriptedTeacher.from_preset("oracle", seed=cfg.env.seed), oracle=GroundTruthOracle(seed=cfg.env.seed), replay_buffer=replay_buffer,  # annopref
        start_frames=cfg.feedback.start, every=cfg.feedback.every, max_queries=cfg.feedback.max, per_round=cfg.feedback.per_round, seed=cfg.env.seed)  # annopref
    feedback.register_callback("round_end", ResetCritic(loss_module, optimizer))  # annopref

    num_updates = int(cfg.collector.frames_per_batch * cfg.optim.utd_ratio)
    collected_frames, history = 0, []
    for tensordict in collector:
        feedback.extend(tensordict)  # annopref
        collected_frames += tensordict.numel()
        replay_buffer.extend(tensordict.reshape(-1))
        metrics = {"frames": collected_frames}
        if feedback.round_due: metrics.update(feedback.run_round())  # annopref
        if collected_frames >= cfg.collector.init_random_frames:
            losses = TensorDict(batch_size=[num_updates])
            for i in range(num_updates):
                sampled = replay_buffer.sample()
                if feedback.reward_updates == 0: sampled = entropy_reward(sampled)  # annopref: PEBBLE's pre-training
                loss_td = loss_module(sampled)
                (loss_td["loss_actor"] + loss_td["loss_qvalue"] + loss_td["loss_alpha"]).backward()
                optimizer.step()
                optimizer.zero_grad(set_to_none=True)
                target_net_updater.step()
                losses[i] = loss_td.select("loss_actor", "loss_qvalue", "loss_alpha").detach()
            metrics.update({f"train/{k}": v.item() for k, v in losses.mean().items()})
        episode_end = tensordict["next", "done"]
        if episode_end.any():
            metrics["train/episode_reward"] = tensordict["next", "episode_reward"][episode_end].mean().item()
        if collected_frames % cfg.logger.eval_iter < cfg.collector.frames_per_batch:
            with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
                rollouts = [eval_env.rollout(10_000, model[0], break_when_any_done=True)
                            for _ in range(cfg.logger.eval_episodes)]
            metrics["eval/reward"] = sum(r["next", "reward"].sum().item() for r in rollouts) / len(rollouts)
        torchrl_logger.info(metrics)
        history.append(metrics)
    collector.shutdown()
    eval_env.close()
    return {"history": history, "replay_buffer": replay_buffer, "train_env": train_env}


@hydra.main(config_path=".", config_name="torchrl_sac_annopref", version_base="1.3")
def main(cfg) -> None:
    train(cfg)


if __name__ == "__main__":
    main()
