"""Components a TorchRL training loop calls: PEBBLE's feedback round, its parts, and its critic reset."""

from torchrl_annopref.hooks.critic_reset import ResetCritic
from torchrl_annopref.hooks.feedback import PreferenceFeedback
from torchrl_annopref.hooks.labelling import LabellingStep
from torchrl_annopref.hooks.relabelling import ReplayRelabeller
from torchrl_annopref.hooks.reward_trainer import RewardTrainer
from torchrl_annopref.hooks.schedule import FeedbackSchedule

__all__ = [
    "FeedbackSchedule",
    "LabellingStep",
    "PreferenceFeedback",
    "ReplayRelabeller",
    "ResetCritic",
    "RewardTrainer",
]
