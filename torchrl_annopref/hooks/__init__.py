"""Components a TorchRL training loop calls: PEBBLE's feedback round."""

from torchrl_annopref.hooks.feedback import PreferenceFeedback

__all__ = ["PreferenceFeedback"]
