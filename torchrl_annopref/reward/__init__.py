from torchrl_annopref.reward.ensemble import ACTIVATIONS, RewardModelEnsemble
from torchrl_annopref.reward.state_entropy import StateEntropyReward
from torchrl_annopref.reward.transform import RewardModelTransform

__all__ = ["ACTIVATIONS", "RewardModelEnsemble", "RewardModelTransform", "StateEntropyReward"]
