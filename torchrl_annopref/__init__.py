"""torchrl-annopref: preference-based RL with step-level explanations, on TorchRL."""

from torchrl_annopref.data import PreferenceBuffer, PreferenceKeys, TrajectoryBuffer
from torchrl_annopref.hooks import PreferenceFeedback, ResetCritic
from torchrl_annopref.objectives import AnnotatedPreferenceLoss
from torchrl_annopref.queries import sample_queries, select_queries
from torchrl_annopref.reward import RewardModelEnsemble, RewardModelTransform, StateEntropyReward
from torchrl_annopref.teachers import (
    GroundTruthOracle,
    IntegratedGradientsOracle,
    MarkProposer,
    MarkRestrictions,
    ScriptedTeacher,
    propose_marks,
)
from torchrl_annopref.training import make_reward_optimizer, train_reward_model

__version__ = "0.1.0.dev0"

__all__ = [
    "AnnotatedPreferenceLoss",
    "GroundTruthOracle",
    "IntegratedGradientsOracle",
    "MarkProposer",
    "MarkRestrictions",
    "PreferenceBuffer",
    "PreferenceFeedback",
    "PreferenceKeys",
    "ResetCritic",
    "RewardModelEnsemble",
    "RewardModelTransform",
    "ScriptedTeacher",
    "StateEntropyReward",
    "TrajectoryBuffer",
    "make_reward_optimizer",
    "propose_marks",
    "sample_queries",
    "select_queries",
    "train_reward_model",
]
