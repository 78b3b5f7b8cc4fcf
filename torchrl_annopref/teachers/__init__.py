"""Simulated trainers: B-Pref scripted teachers and step-level explanation oracles.

One module per job: ``scripted`` (the teachers), ``oracles`` (the explainers and their factory),
``marks`` (how scores become marks; the random-marks control), ``proposals`` (the marks the reward
model being trained proposes to a person), ``attribution`` (per-step
Integrated Gradients) and ``expert`` (the checkpoint of the expert an IG oracle explains).
"""

from torchrl_annopref.teachers.attribution import integrated_gradients
from torchrl_annopref.teachers.expert import (
    EXPERT_CHECKPOINT_KEYS,
    build_expert_networks,
    load_expert_actor,
    load_expert_checkpoint,
    load_expert_critic,
    save_expert_checkpoint,
)
from torchrl_annopref.teachers.marks import MarkRestrictions, RandomMarks
from torchrl_annopref.teachers.oracles import (
    ORACLES,
    ExplanationOracle,
    GroundTruthOracle,
    IntegratedGradientsOracle,
    make_explanation_oracle,
)
from torchrl_annopref.teachers.proposals import PROPOSAL_PREFERENCES, MarkProposer, propose_marks
from torchrl_annopref.teachers.scripted import PRESETS, ScriptedTeacher, myopic_returns

__all__ = [
    "PRESETS",
    "ScriptedTeacher",
    "myopic_returns",
    "MarkRestrictions",
    "ExplanationOracle",
    "GroundTruthOracle",
    "IntegratedGradientsOracle",
    "RandomMarks",
    "ORACLES",
    "make_explanation_oracle",
    "MarkProposer",
    "PROPOSAL_PREFERENCES",
    "propose_marks",
    "integrated_gradients",
    "EXPERT_CHECKPOINT_KEYS",
    "build_expert_networks",
    "save_expert_checkpoint",
    "load_expert_checkpoint",
    "load_expert_critic",
    "load_expert_actor",
]
