"""Components a TorchRL training loop calls: PEBBLE's feedback round and its critic reset."""

from torchrl_annopref.hooks.critic_reset import ResetCritic
from torchrl_annopref.hooks.feedback import PreferenceFeedback

__all__ = ["PreferenceFeedback", "ResetCritic"]
