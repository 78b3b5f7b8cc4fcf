"""A labelling app for real humans: preferences and step annotations in the browser.

Trainer side: :class:`HumanTeacher` (or :class:`QueryQueue` directly) publishes
queries into a run directory and collects the labels. Person side:
``python -m torchrl_annopref.human RUN_DIR`` serves them. See docs/human.md.
"""

from torchrl_annopref.human.physics import DMCPhysicsState
from torchrl_annopref.human.queue import QueryClosed, QueryConflict, QueryQueue
from torchrl_annopref.human.render import DMCRenderer, FrameCache
from torchrl_annopref.human.teacher import HumanTeacher

__all__ = [
    "DMCPhysicsState",
    "DMCRenderer",
    "FrameCache",
    "HumanTeacher",
    "QueryClosed",
    "QueryConflict",
    "QueryQueue",
    "create_app",
]


def create_app(*args, **kwargs):
    """See :func:`torchrl_annopref.human.app.create_app` (imported lazily: needs fastapi)."""
    from torchrl_annopref.human.app import create_app as _create_app

    return _create_app(*args, **kwargs)
