"""The labelling web app (FastAPI), serving one run directory's queries.

Endpoints (all JSON errors look like ``{"error": {"status": 404, "message": "..."}}``):

=======  ==========================================  =============================================
GET      ``/``                                       the page (plain HTML/JS/CSS from ``static/``)
GET      ``/api/status``                             counts (total, pending, labelled, skipped, consumed,
                                                     withdrawn) and ``finished``: the run wants no more
GET      ``/api/next``                               the oldest pending query (``{"query": null}`` when none)
GET      ``/api/queries/{id}``                       one query: length, fps, frames ready, label
GET      ``/api/queries/{id}/frames/{seg}/{t}.jpg``  one JPEG frame (rendered on demand, cached on disk)
POST     ``/api/queries/{id}/label``                 answer a query: 201 (200: this answer was stored already),
                                                     409 if answered otherwise, 410 if the run wants no more
POST     ``/api/undo``                               withdraw this labeller's last answer (409 if consumed)
=======  ==========================================  =============================================

Requests carry ``X-Labeller: <id>`` (the page makes one per browser tab) so
undo only touches the caller's own answers, and, when the app has a token,
``Authorization: Bearer <token>`` or ``?token=<token>``. A state-changing request
(any method but GET/HEAD/OPTIONS) must be ``Content-Type: application/json`` (else 415)
and, when it carries ``Origin`` (or, without one, ``Referer``), come from the app's own
host (else 403): a form or a script on another site cannot label or undo.

:func:`server_config` is the uvicorn configuration to serve the app with (and
:func:`run_server` runs it, as the command line does): every
connection must deliver a complete request within ``request_timeout`` seconds,
at most ``max_connections`` are open at a time (one waiting for a request is
closed to make room, those never answered first), and the server's log is
rate-limited (:class:`RateLimitFilter`).
"""

from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import FastAPI

from torchrl_annopref.human._guard import LOCAL_HOSTS, Guard, check_host_patterns
from torchrl_annopref.human._guard import SECURITY_HEADERS as SECURITY_HEADERS  # the headers on every response
from torchrl_annopref.human._routes import ApiError as ApiError  # a route's JSON error
from torchrl_annopref.human._routes import LabelIn, Routes, install_error_handlers
from torchrl_annopref.human._server import RateLimitFilter, run_server, server_config
from torchrl_annopref.human.queue import QueryQueue
from torchrl_annopref.human.render import FrameCache, Renderer

__all__ = ["create_app", "LabelIn", "server_config", "run_server", "RateLimitFilter", "LOCAL_HOSTS"]


def create_app(
    run_dir,
    *,
    renderer: Renderer | None = None,
    token: str | None = None,
    max_body: int = 64 * 1024,
    allowed_hosts: list[str] | None = None,
    prerender: int = 4,
    frame_timeout: float = 30.0,
    start_renderer: bool = True,
) -> FastAPI:
    """The labelling app for ``run_dir``.

    Args:
        run_dir: the run directory (or a :class:`QueryQueue` on it).

    Keyword Args:
        renderer: frames from a query (default :class:`~torchrl_annopref.human.DMCRenderer`).
        token: if set, every request must carry it.
        max_body: request bodies over this many bytes get 413.
        allowed_hosts: ``Host`` names accepted (against DNS rebinding); default :data:`LOCAL_HOSTS`
            (localhost names), token or not; ``["*"]`` accepts any.
        prerender: pending queries rendered ahead in the background.
        frame_timeout: seconds a frame request waits for the renderer before 503.
        start_renderer: start the background render thread with the app (tests may defer it).
    """
    queue = run_dir if isinstance(run_dir, QueryQueue) else QueryQueue(run_dir)
    if renderer is None:
        from torchrl_annopref.human.render import DMCRenderer

        renderer = DMCRenderer()
    frames = FrameCache(queue, renderer, prerender=prerender)
    app = FastAPI(
        title="torchrl-annopref labelling",
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
        lifespan=_lifespan(frames, start_renderer),
    )
    app.state.queue, app.state.frames = queue, frames
    allowed_hosts = check_host_patterns(LOCAL_HOSTS if allowed_hosts is None else list(allowed_hosts))
    app.add_middleware(Guard, token=token, max_body=max_body, allowed_hosts=allowed_hosts)
    install_error_handlers(app)
    Routes(queue, frames, frame_timeout=frame_timeout).register(app)
    return app


def _lifespan(frames: FrameCache, start_renderer: bool):
    """The app's start and stop: the background renderer runs while the app serves."""

    @asynccontextmanager
    async def lifespan(app):
        if start_renderer:
            frames.start()
        try:
            yield
        finally:
            frames.stop()

    return lifespan
