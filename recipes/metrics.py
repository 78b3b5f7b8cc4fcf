"""The recipe's metrics: a CSV row per record in the run directory, and wandb (offline by default)."""

from __future__ import annotations

import csv
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

CSV_FIELDS = [
    "step",
    "time",
    "fps",
    "train/return",
    "train/learned_return",
    "eval/return",
    "eval/score",
    "eval/learned_return",
    "loss/actor",
    "loss/qvalue",
    "loss/alpha",
    "alpha",
    "reward/loss_preference",
    "reward/loss_annotation",
    "reward/loss_structural",
    "reward/preference_accuracy",
    "reward/epoch",
    "feedback/labels",
    "feedback/queries",
    "feedback/annotated",
    "feedback/rounds",
    "reward_quality/pearson",
    "reward_quality/spearman",
    "reward_quality/accuracy",
    "reward_quality/pairs",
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
                exp_name=run_dir.as_posix().replace("/", "-"),
                offline=cfg.logger.mode == "offline",
                save_dir=str(run_dir),
                project=cfg.logger.project,
                id=run_id,
                resume="allow",
                config=OmegaConf.to_container(cfg, resolve=True),
            )
            id_file.write_text(self.wandb.experiment.id)

    def __call__(self, step: int, metrics: dict) -> None:
        """Writes ``metrics`` (numbers or one-element tensors, read here) at ``step``."""
        metrics = {k: float(v) for k, v in metrics.items()}
        row = {k: v for k, v in metrics.items() if k in CSV_FIELDS}
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, CSV_FIELDS).writerow({"step": step, **row})
        if self.wandb is not None:
            for key, value in metrics.items():
                self.wandb.log_scalar(key, value, step=step)
