"""Trains the IG oracle's expert: SAC on the true reward, saved as an expert checkpoint.

    python recipes/train_expert.py [preset=quick] [env.name=cheetah-run] [expert_out=expert.pt]

It is ``sac_annopref.py`` with ``method=sac`` (same builders and loop): its config, ``train_expert.yaml``, is
``config.yaml`` with the ``method`` group set to ``sac`` (``method/sac.yaml``), so the run's stored ``config.yaml``
is the one that ran. At the end the agent's actor and first Q network are written in the format of
:func:`torchrl_annopref.teachers.save_expert_checkpoint`, for
``python recipes/sac_annopref.py feedback.expert_path=<expert_out>``.
"""

from __future__ import annotations

from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl._utils import logger as torchrl_logger

from recipes.envs import env_dims, make_env
from recipes.sac_agent import SACAgent
from recipes.sac_annopref import run
from torchrl_annopref.teachers import save_expert_checkpoint


@hydra.main(config_path=".", config_name="train_expert", version_base="1.3")
def main(cfg: DictConfig) -> None:
    summary = run(cfg)
    # Rebuild the agent from the run's last checkpoint and export its networks.
    obs_dim, act_dim = env_dims(cfg.env)
    env = make_env(cfg.env, cfg.env.seed)
    agent = SACAgent(obs_dim, act_dim, env.action_spec, cfg)
    env.close()
    agent.load_state_dict(
        torch.load(Path(cfg.run_dir) / "checkpoint.pt", weights_only=False, map_location="cpu")["agent"]
    )
    actor, critic = agent.expert_networks()
    config = {
        "num_cells": list(cfg.network.num_cells),
        "activation": "relu",
        "frame_skip": cfg.env.frame_skip,
        "total_frames": cfg.collector.total_frames,
        "eval_return": summary.get("eval/return"),
    }
    save_expert_checkpoint(
        cfg.expert_out,
        actor=actor,
        critic=critic,
        config=config,
        env_name=cfg.env.name,
        observation_dim=obs_dim,
        action_dim=act_dim,
    )
    torchrl_logger.info(f"expert saved to {cfg.expert_out}: {OmegaConf.to_yaml(config)}")


if __name__ == "__main__":
    main()
