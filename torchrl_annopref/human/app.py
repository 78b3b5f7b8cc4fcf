"""The labelling web app (FastAPI), serving one run directory's queries.

Endpoints (all JSON errors look like ``{"error": {"status": 404, "message": "..."}}``):

=======  ==========================================  =============================================
GET      ``/``                                       the page (plain HTML/JS/CSS from ``static/``)
GET      ``/api/status``                             counts: total, pending, labelled, skipped, consumed
GET      ``/api/next``                               the oldest pending query (``{"query": null}`` when none)
GET      ``/api/queries/{id}``                       one query: length, fps, frames ready, label
GET      ``/api/queries/{id}/frames/{seg}/{t}.jpg``  one JPEG frame (rendered on demand, cached on disk)
POST     ``/api/queries/{id}/label``                 answer a query: 201, or 409 if already answered
POST     ``/api/undo``                               withdraw this labeller's last answer (409 if consumed)
=======  ==========================================  =============================================

Requests carry ``X-Labeller: <id>`` (the page makes one per browser tab) so
undo only touches the caller's own answers, and, when the app has a token,
``Authorization: Bearer <token>`` or ``?token=<token>``.
"""

from __future__ import annotations

import hmac
import re
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from pydantic import BaseModel, ConfigDict, StrictBool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.middleware.trustedhost import TrustedHostMiddleware

from torchrl_annopref.human.queue import QUERY_ID_RE, QueryConflict, QueryQueue, parse_preference
from torchrl_annopref.human.render import FrameCache, Renderer

__all__ = ["create_app", "LabelIn"]

_LABELLER_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_STATIC = {"app.js": "text/javascript", "app.css": "text/css"}


class LabelIn(BaseModel):
    """Body of ``POST /api/queries/{id}/label``."""

    model_config = ConfigDict(extra="forbid")
    preference: str | float
    explanation_0: list[StrictBool] | None = None
    explanation_1: list[StrictBool] | None = None
    annotated: StrictBool | None = None


class ApiError(Exception):
    def __init__(self, status: int, message: str):
        self.status, self.message = status, message


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": {"status": status, "message": message}}, status_code=status)


class _Guard:
    """ASGI middleware: access token and request body size, before any route runs."""

    def __init__(self, app, *, token: str | None, max_body: int):
        self.app, self.token, self.max_body = app, token, max_body

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        # The page shell and its script/style are the same for everyone and hold no data;
        # everything under /api/ (queries, frames, labels) needs the token.
        public = scope["path"] == "/" or scope["path"].startswith("/static/")
        if self.token is not None and not public and not self._authorised(scope, headers):
            return await _error(401, "missing or wrong access token (header 'Authorization: Bearer TOKEN' "
                                     "or query parameter ?token=TOKEN).")(scope, receive, send)
        declared = headers.get("content-length")
        if declared is not None:
            if not declared.isdigit():
                return await _error(400, "invalid Content-Length.")(scope, receive, send)
            if int(declared) > self.max_body:
                return await _error(413, f"request body over {self.max_body} bytes.")(scope, receive, send)
        if scope["method"] in ("GET", "HEAD", "OPTIONS"):
            return await self.app(scope, receive, send)
        # Bodies are small: read all of it (at most max_body + 1 bytes) before the app sees any.
        body, more = b"", True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > self.max_body:
                return await _error(413, f"request body over {self.max_body} bytes.")(scope, receive, send)
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    def _authorised(self, scope, headers) -> bool:
        offered = []
        auth = headers.get("authorization", "")
        if auth.lower().startswith("bearer "):
            offered.append(auth[7:].strip())
        from urllib.parse import parse_qs

        offered += parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token", [])
        return any(hmac.compare_digest(o.encode(), self.token.encode()) for o in offered)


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
        allowed_hosts: ``Host`` headers accepted (against DNS rebinding); default: localhost names
            only, or any when a token is set.
        prerender: pending queries rendered ahead in the background.
        frame_timeout: seconds a frame request waits for the renderer before 503.
        start_renderer: start the background render thread with the app (tests may defer it).
    """
    queue = run_dir if isinstance(run_dir, QueryQueue) else QueryQueue(run_dir)
    if renderer is None:
        from torchrl_annopref.human.render import DMCRenderer

        renderer = DMCRenderer()
    frames = FrameCache(queue, renderer, prerender=prerender)

    @asynccontextmanager
    async def lifespan(app):
        if start_renderer:
            frames.start()
        try:
            yield
        finally:
            frames.stop()

    app = FastAPI(title="torchrl-annopref labelling", docs_url=None, redoc_url=None, openapi_url=None,
                  lifespan=lifespan)
    app.state.queue, app.state.frames = queue, frames

    if allowed_hosts is None:
        allowed_hosts = ["*"] if token else ["127.0.0.1", "localhost", "[::1]", "testserver"]
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=allowed_hosts)
    app.add_middleware(_Guard, token=token, max_body=max_body)

    @app.exception_handler(ApiError)
    async def _api_error(request, err: ApiError):
        return _error(err.status, err.message)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request, err: StarletteHTTPException):
        return _error(err.status_code, str(err.detail))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request, err: RequestValidationError):
        parts = []
        for e in err.errors():
            where = ".".join(str(p) for p in e.get("loc", ()) if p != "body")
            parts.append(f"{where or 'body'}: {e.get('msg')}")
        return _error(422, "invalid request: " + "; ".join(parts))

    def _query(qid: str) -> dict:
        if not QUERY_ID_RE.match(qid):
            raise ApiError(404, "unknown query id (ids are 32 hex digits).")
        query = queue.get(qid)
        if query is None:
            raise ApiError(404, f"unknown query id {qid}.")
        return query

    def _labeller(request: Request) -> str:
        labeller = request.headers.get("x-labeller", "anonymous")
        if not _LABELLER_RE.match(labeller):
            raise ApiError(400, "X-Labeller must be 1-64 characters of letters, digits, '_' or '-'.")
        return labeller

    def _describe(query: dict) -> dict:
        qid, T = query["qid"], query["length"]
        label = query["label"]
        return {
            "id": qid,
            "index": query["index"],
            "length": T,
            "fps": query["render"].get("fps", 20.0),
            "env_name": query["render"].get("env_name"),
            "frames_ready": frames.ready(qid, T),
            "render_error": frames.error(qid),
            "label": None if label is None else label.as_json(),
        }

    @app.get("/", response_class=HTMLResponse)
    def index():
        return HTMLResponse(_static_text("index.html"), headers={"Cache-Control": "no-store"})

    @app.get("/static/{name}")
    def static(name: str):
        if name not in _STATIC:  # a fixed allow-list: no user string reaches a path
            raise ApiError(404, "no such file.")
        return HTMLResponse(_static_text(name), media_type=_STATIC[name], headers={"Cache-Control": "no-store"})

    @app.get("/api/status")
    def status():
        return queue.counts()

    @app.get("/api/next")
    def next_query(after: str | None = None):
        pending = queue.pending_ids()
        if after is not None and after in pending and len(pending) > 1:
            # "after" lets a tab move past a query it is showing without answering it
            i = pending.index(after)
            pending = pending[i + 1:] + pending[:i]
        counts = queue.counts()
        if not pending:
            return {"query": None, "status": counts}
        query = queue.get(pending[0])
        frames.request(query["qid"])
        return {"query": _describe(query), "status": counts}

    @app.get("/api/queries/{qid}")
    def get_query(qid: str):
        return _describe(_query(qid))

    @app.get("/api/queries/{qid}/frames/{seg}/{t}.jpg")
    def frame(qid: str, seg: int, t: int):
        query = _query(qid)
        if seg not in (0, 1):
            raise ApiError(404, "segment must be 0 or 1.")
        if not 0 <= t < query["length"]:
            raise ApiError(404, f"step must be in [0, {query['length']}).")
        try:
            path = frames.frame_path(qid, seg, t, timeout=frame_timeout)
        except TimeoutError as err:
            raise ApiError(503, str(err)) from None
        except RuntimeError as err:
            raise ApiError(500, str(err)) from None
        return FileResponse(path, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=86400"})

    @app.post("/api/queries/{qid}/label", status_code=201)
    def label(qid: str, body: LabelIn, request: Request):
        labeller = _labeller(request)
        query = _query(qid)
        try:
            choice = parse_preference(body.preference)
        except ValueError as err:
            raise ApiError(400, str(err)) from None
        T = query["length"]
        for name in ("explanation_0", "explanation_1"):
            mask = getattr(body, name)
            if mask is not None and len(mask) != T:
                raise ApiError(422, f"{name} must have one entry per step: T={T}, got {len(mask)}.")
        try:
            stored = queue.add_label(qid, choice, body.explanation_0, body.explanation_1,
                                     annotated=body.annotated, labeller=labeller)
        except QueryConflict as err:
            raise ApiError(409, str(err)) from None
        except KeyError:
            raise ApiError(404, f"unknown query id {qid}.") from None
        except ValueError as err:
            raise ApiError(422, str(err)) from None
        return {"label": stored.as_json(), "status": queue.counts()}

    @app.post("/api/undo")
    def undo(request: Request):
        labeller = _labeller(request)
        try:
            undone = queue.undo_last(labeller)
        except LookupError as err:
            raise ApiError(404, str(err)) from None
        except QueryConflict as err:
            raise ApiError(409, str(err)) from None
        return {"undone": undone.as_json(), "status": queue.counts()}

    return app


def _static_text(name: str) -> str:
    return (Path(__file__).parent / "static" / name).read_text(encoding="utf-8")
