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

import copy
import gc
import hmac
import json
import logging
import math
import random
import re
import resource
import threading
import time
from contextlib import asynccontextmanager
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, StrictStr, field_validator
from starlette.exceptions import HTTPException as StarletteHTTPException

from torchrl_annopref._utils import check_int, check_number
from torchrl_annopref.human.queue import QUERY_ID_RE, QueryClosed, QueryConflict, QueryQueue, parse_preference
from torchrl_annopref.human.render import FrameCache, Renderer

__all__ = ["create_app", "LabelIn", "server_config", "run_server", "RateLimitFilter", "LOCAL_HOSTS"]

_LABELLER_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_STATIC = {"app.js": "text/javascript", "app.css": "text/css"}
LOCAL_HOSTS = ["127.0.0.1", "localhost", "[::1]", "testserver"]  #: Host names accepted by default
_SAFE_METHODS = ("GET", "HEAD", "OPTIONS")
# On every response. The page is plain files from static/ (no inline script or style), its
# frames and API calls are same-origin: nothing else may load, frame it or read its frames.
SECURITY_HEADERS = [
    (
        b"content-security-policy",
        b"default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; "
        b"connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'",
    ),
    (b"x-frame-options", b"DENY"),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"same-origin"),
    (b"cross-origin-resource-policy", b"same-origin"),
    (b"cross-origin-opener-policy", b"same-origin"),
]


class LabelIn(BaseModel):
    """Body of ``POST /api/queries/{id}/label``."""

    model_config = ConfigDict(extra="forbid")
    preference: StrictStr | StrictFloat  # strict: a JSON true must not become 1.0
    explanation_0: list[StrictBool] | None = None
    explanation_1: list[StrictBool] | None = None
    annotated: StrictBool | None = None
    toggles: StrictInt | None = Field(default=None, ge=0, le=1_000_000)  # mark flips the page counted
    proposals_shown: StrictBool | None = None  # the page showed the model's proposed marks

    @field_validator("preference", mode="before")
    @classmethod
    def _not_a_boolean(cls, value):
        if isinstance(value, bool):
            raise ValueError(
                f"must be 'left', 'right', 'equal', 'skip', 0, 0.5 or 1, not the JSON boolean {str(value).lower()}"
            )
        return value


class ApiError(Exception):
    def __init__(self, status: int, message: str):
        self.status, self.message = status, message


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": {"status": status, "message": message}}, status_code=status)


def _host_of(header: str) -> str:
    """The host name of a ``Host`` header, lower-case, without its port (IPv6 keeps its brackets)."""
    header = header.strip().lower()
    if header.startswith("["):
        return header[: header.find("]") + 1] if "]" in header else ""
    return header.split(":")[0]


def _check_host_patterns(patterns: list[str]) -> list[str]:
    """``patterns`` lower-cased, or ValueError naming the first that is not a name, ``*.domain`` or ``*``."""
    for pattern in patterns:
        if (
            not isinstance(pattern, str)
            or not pattern
            or "*" in pattern[1:]
            or (pattern.startswith("*") and pattern != "*" and not pattern.startswith("*."))
        ):
            raise ValueError(f"allowed_hosts: {pattern!r} is not a host name, '*.domain' or '*'.")
    return [p.lower() for p in patterns]


def _host_allowed(host: str, patterns: list[str]) -> bool:
    return any(p == "*" or host == p or (p.startswith("*.") and host.endswith(p[1:])) for p in patterns)


class _Guard:
    """ASGI middleware, before any route runs: security headers on every response, the ``Host``
    header (against DNS rebinding), the access token, same-origin JSON for state-changing
    requests, and the request body size."""

    def __init__(self, app, *, token: str | None, max_body: int, allowed_hosts: list[str]):
        self.app, self.token, self.max_body, self.allowed_hosts = app, token, max_body, allowed_hosts

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def send_secured(message):
            if message["type"] == "http.response.start":
                present = {k.lower() for k, _ in message.get("headers", [])}
                extra = [(k, v) for k, v in SECURITY_HEADERS if k not in present]
                message = {**message, "headers": [*message.get("headers", []), *extra]}
            await send(message)

        await self._guarded(scope, receive, send_secured)

    async def _guarded(self, scope, receive, send):
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        host = _host_of(headers.get("host", ""))
        if not _host_allowed(host, self.allowed_hosts):
            return await _error(
                400,
                f"Host {headers.get('host', '')!r} is not served here (accepted: "
                f"{', '.join(self.allowed_hosts)}); start the app with --allowed-host "
                f"NAME to accept another name.",
            )(scope, receive, send)
        # The page shell and its script/style are the same for everyone and hold no data;
        # everything under /api/ (queries, frames, labels) needs the token.
        public = scope["path"] == "/" or scope["path"].startswith("/static/")
        if self.token is not None and not public and not self._authorised(scope, headers):
            return await _error(
                401,
                "missing or wrong access token (header 'Authorization: Bearer TOKEN' or query parameter ?token=TOKEN).",
            )(scope, receive, send)
        declared = headers.get("content-length")
        if declared is not None:
            if not declared.isdigit():
                return await _error(400, "invalid Content-Length.")(scope, receive, send)
            if int(declared) > self.max_body:
                return await _error(413, f"request body over {self.max_body} bytes.")(scope, receive, send)
        if scope["method"] in _SAFE_METHODS:
            return await self.app(scope, receive, send)
        refusal = _cross_site_refusal(headers)
        if refusal is not None:
            return await _error(*refusal)(scope, receive, send)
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
        refusal = _json_refusal(body)
        if refusal is not None:
            return await _error(422, f"invalid request: {refusal}")(scope, receive, send)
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
        offered += parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token", [])
        token = self.token or ""  # only called with a token set
        return any(hmac.compare_digest(o.encode(), token.encode()) for o in offered)


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text} is out of range for a number")
    return value


def _no_duplicates(pairs: list) -> dict:
    keys = [k for k, _ in pairs]
    twice = sorted({k for k in keys if keys.count(k) > 1})
    if twice:
        raise ValueError(f"the key(s) {twice} appear more than once")
    return dict(pairs)


def _json_refusal(body: bytes) -> str | None:
    """Why ``body`` is not strict JSON (UTF-8, no NaN or Infinity, no key twice), or None (an empty body is
    the route's business). Python's parser, which the routes use, accepts all three."""
    if not body:
        return None
    try:
        json.loads(
            body.decode("utf-8-sig"),
            parse_constant=_refuse_constant,
            parse_float=_finite,
            object_pairs_hook=_no_duplicates,
        )
    except UnicodeDecodeError:
        return "the body is not UTF-8 text."
    except ValueError as err:  # json.JSONDecodeError is one
        return f"the body is not valid JSON: {err}."
    return None


def _cross_site_refusal(headers: dict) -> tuple[int, str] | None:
    """Why a state-changing request is refused as possibly cross-site, or None.

    A plain HTML form can only send form or text bodies and no custom header; a script on
    another origin that sends JSON triggers a CORS preflight, which this app never grants.
    Browsers send ``Origin`` with every POST; ``Referer`` is the fallback when a privacy
    setting drops it. A request with neither (curl, scripts) is not from a web page.
    """
    host = headers.get("host", "").lower()
    for name in ("origin", "referer"):
        value = headers.get(name)
        if value is None:
            continue
        parts = urlsplit(value)
        if parts.scheme not in ("http", "https") or parts.netloc.lower() != host:
            return 403, (
                f"cross-origin request refused: {name.capitalize()} {value!r} is not this app (Host {host!r})."
            )
        break  # Origin present and right: Referer is not consulted
    ctype = headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "application/json":
        return 415, (f"state-changing requests must have Content-Type: application/json (got {ctype or 'none'!r}).")
    return None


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

    @asynccontextmanager
    async def lifespan(app):
        if start_renderer:
            frames.start()
        try:
            yield
        finally:
            frames.stop()

    app = FastAPI(
        title="torchrl-annopref labelling", docs_url=None, redoc_url=None, openapi_url=None, lifespan=lifespan
    )
    app.state.queue, app.state.frames = queue, frames

    allowed_hosts = _check_host_patterns(LOCAL_HOSTS if allowed_hosts is None else list(allowed_hosts))
    app.add_middleware(_Guard, token=token, max_body=max_body, allowed_hosts=allowed_hosts)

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
            "proposals": query["proposals"],
            "label": None if label is None else label.as_json(),
        }

    @app.api_route("/", methods=["GET", "HEAD"], response_class=HTMLResponse)
    def index():
        return HTMLResponse(_static_text("index.html"), headers={"Cache-Control": "no-store"})

    @app.api_route("/static/{name}", methods=["GET", "HEAD"])
    def static(name: str):
        if name not in _STATIC:  # a fixed allow-list: no user string reaches a path
            raise ApiError(404, "no such file.")
        return HTMLResponse(_static_text(name), media_type=_STATIC[name], headers={"Cache-Control": "no-store"})

    def _status() -> dict:
        return {**queue.counts(), "finished": queue.run_state()["finished"]}

    @app.api_route("/api/status", methods=["GET", "HEAD"])
    def status():
        return _status()

    @app.api_route("/api/next", methods=["GET", "HEAD"])
    def next_query(request: Request, after: str | None = None):
        qid = queue.next_pending(after)  # "after" lets a tab move past a query without answering it
        counts = _status()
        query = None if qid is None else queue.get(qid)
        if query is None:  # none pending (or it was removed since)
            return {"query": None, "status": counts}
        if request.method == "GET":  # the page shows what it gets: the answer's time starts here
            queue.mark_shown(query["qid"], _labeller(request))
        frames.request(query["qid"])
        return {"query": _describe(query), "status": counts}

    @app.api_route("/api/queries/{qid}", methods=["GET", "HEAD"])
    def get_query(qid: str):
        return _describe(_query(qid))

    @app.api_route("/api/queries/{qid}/frames/{seg}/{t}.jpg", methods=["GET", "HEAD"])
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
        if not QUERY_ID_RE.match(qid):
            raise ApiError(404, "unknown query id (ids are 32 hex digits).")
        try:
            choice = parse_preference(body.preference)
        except ValueError as err:
            raise ApiError(400, str(err)) from None
        # add_label checks the id and the mask lengths itself: no need to load the query's tensors here
        try:
            stored = queue.add_label(
                qid,
                choice,
                body.explanation_0,
                body.explanation_1,
                annotated=body.annotated,
                labeller=labeller,
                toggles=body.toggles,
                proposals_shown=body.proposals_shown,
            )
        except QueryClosed as err:  # the run wants no more answers: refused before anything was stored
            raise ApiError(410, str(err)) from None
        except QueryConflict as err:
            raise ApiError(409, str(err)) from None
        except KeyError:
            raise ApiError(404, f"unknown query id {qid}.") from None
        except ValueError as err:
            raise ApiError(422, str(err)) from None
        answer = {"label": stored.as_json(), "status": _status()}
        # The same answer already stored (its first reply was lost): saved, not a conflict.
        return JSONResponse(answer, status_code=200) if stored.repeated else answer

    @app.post("/api/undo")
    def undo(request: Request):
        labeller = _labeller(request)
        try:
            undone = queue.undo_last(labeller)
        except LookupError as err:
            raise ApiError(404, str(err)) from None
        except QueryConflict as err:
            raise ApiError(409, str(err)) from None
        return {"undone": undone.as_json(), "status": _status()}

    return app


def run_server(config, sockets=None) -> None:
    """Serves ``config`` (:func:`server_config`) until the server is stopped (Ctrl+C, SIGTERM).

    First the garbage collector is told to leave alone what is loaded by then (``gc.freeze()``):
    torch and the app make ~460k long-lived objects, and a full collection walking them paused the
    server for 200-350 ms, which connection churn (a flood, or the request deadline closing idle
    connections) triggers more often. Objects made later are still collected.
    """
    import uvicorn

    gc.collect()
    gc.freeze()
    uvicorn.Server(config).run(sockets=sockets)


def _static_text(name: str) -> str:
    return (Path(__file__).parent / "static" / name).read_text(encoding="utf-8")


class RateLimitFilter(logging.Filter):
    """Lets at most ``max_records`` log records through per ``interval`` seconds and drops the rest.

    A flood of clients must not fill the disk with log: 21,000 half-open connections once wrote
    113 MB in 30 s. The first record let through after a drop ends with how many were dropped;
    ``dropped`` counts them all. Thread-safe (the app logs from its worker threads too).

    Examples:
        >>> import logging
        >>> clock = [0.0]
        >>> limit = RateLimitFilter(max_records=2, interval=10.0, clock=lambda: clock[0])
        >>> records = [logging.LogRecord("x", logging.WARNING, "", 0, "event %d", (i,), None) for i in range(5)]
        >>> [limit.filter(r) for r in records]
        [True, True, False, False, False]
        >>> clock[0] = 10.0
        >>> later = logging.LogRecord("x", logging.WARNING, "", 0, "event later", None, None)
        >>> limit.filter(later), later.getMessage(), limit.dropped
        (True, 'event later [3 earlier log records dropped by the rate limit]', 3)
    """

    def __init__(self, max_records: int = 20, interval: float = 10.0, clock=time.monotonic):
        super().__init__()
        if max_records < 1 or interval <= 0:
            raise ValueError(f"need max_records >= 1 and interval > 0, got {max_records} and {interval}.")
        self.max_records, self.interval, self.clock = max_records, interval, clock
        self.dropped = 0
        self._window_start, self._passed, self._unreported = clock(), 0, 0
        self._lock = threading.Lock()

    def filter(self, record: logging.LogRecord) -> bool:
        with self._lock:
            now = self.clock()
            if now - self._window_start >= self.interval:
                self._window_start, self._passed = now, 0
            if self._passed >= self.max_records:
                self.dropped += 1
                self._unreported += 1
                return False
            self._passed += 1
            unreported, self._unreported = self._unreported, 0
        if unreported:
            record.msg = f"{record.getMessage()} [{unreported} earlier log records dropped by the rate limit]"
            record.args = None
        return True


_log = logging.getLogger("uvicorn.error")


def _limited_h11_protocol(request_timeout: float, max_connections: int, max_header_bytes: int) -> type:
    """uvicorn's h11 protocol, plus a deadline for each request, a cap on open connections and a
    bound on the request head.

    h11's ``max_incomplete_event_size`` bounds only a head still incomplete after a read: a
    100 KB head that arrives in one read was served. So the head's bytes are counted here as
    they arrive, and one over ``max_header_bytes`` gets the app's JSON 400 and the connection
    is closed, however it was split into reads.

    uvicorn 0.57 bounds neither a connection that sends nothing nor one that sends a partial
    request: ``timeout_keep_alive`` starts only after a response, and ``limit_concurrency``
    answers 503 to *every* request once that many connections are open, idle ones included
    (measured: 200 idle connections with ``limit_concurrency=100`` turned every label into a
    503). So: a request (head and body) must be complete ``request_timeout`` seconds after the
    connection opened or its previous response ended (a random 50-100 % of it, so that
    connections opened together by a flood are not all closed, and reopened, in the same
    instant), or the connection is closed; and when a
    connection beyond ``max_connections`` arrives, one that is waiting for a request is closed to
    make room: the oldest that never completed one, else the one kept alive longest. A connection
    busy with a request is never closed, and a labeller's kept-alive tab outlives a flood of
    connections that never send a whole request.
    """
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    # connections owing a request -> their deadline timer, oldest first: new ones, kept-alive ones
    fresh: dict = {}
    kept: dict = {}

    class LimitedH11Protocol(H11Protocol):
        def connection_made(self, transport):
            super().connection_made(transport)
            self._answered = False
            if len(self.connections) > max_connections:
                victim = next(iter(fresh), None) or next(iter(kept), None)
                if victim is None:  # every open connection is busy with a request: refuse this one
                    self.connections.discard(self)
                    transport.abort()
                    _log.warning("connection limit (%d) reached, all busy: refused a connection", max_connections)
                    return
                _log.warning(
                    "connection limit (%d) reached: closed a connection waiting for a request", max_connections
                )
                victim._close()
            self._arm()

        def _arm(self):
            self._disarm()
            delay = request_timeout * random.uniform(0.5, 1.0)
            (kept if self._answered else fresh)[self] = self.loop.call_later(delay, self._timed_out)

        def _disarm(self):
            timer = fresh.pop(self, None) or kept.pop(self, None)
            if timer is not None:
                timer.cancel()

        def _close(self):
            self._disarm()
            self.connections.discard(self)  # counted out now, not when the loop calls connection_lost
            self.transport.abort()

        def _timed_out(self):
            _log.info("closed a connection that sent no complete request in time (%.3g s at most)", request_timeout)
            self._close()

        def data_received(self, data):
            if self.conn.their_state is h11.IDLE and self._head_too_large(data):
                _log.info("refused a request head over %d bytes", max_header_bytes)
                message = f"request head over {max_header_bytes} bytes.".encode()
                body = b'{"error": {"status": 400, "message": "' + message + b'"}}'
                self.transport.write(
                    b"HTTP/1.1 400 Bad Request\r\ncontent-type: application/json\r\n"
                    b"connection: close\r\ncontent-length: %d\r\n\r\n" % len(body) + body
                )
                self._close()
                return
            super().data_received(data)
            if self.conn.their_state is h11.DONE:  # the whole request is in: the app has it now
                self._disarm()

        def _head_too_large(self, data: bytes) -> bool:
            """Counts the bytes of the head being received; True once they pass the bound."""
            seen = getattr(self, "_head", b"") + data
            end = seen.find(b"\r\n\r\n")
            if end >= 0:
                self._head = b""  # the head is complete; its body, and the next request, are not counted
                return end + 4 > max_header_bytes
            self._head = seen
            return len(seen) > max_header_bytes

        def on_response_complete(self):
            super().on_response_complete()
            self._answered = True
            if not self.transport.is_closing() and self.conn.their_state is not h11.DONE:
                self._arm()  # waiting for the next request on a kept-alive connection

        def connection_lost(self, exc):
            self._disarm()
            super().connection_lost(exc)

    return LimitedH11Protocol


def server_config(
    app,
    host: str = "127.0.0.1",
    port: int = 8765,
    *,
    request_timeout: float = 10.0,
    timeout_keep_alive: int = 5,
    max_connections: int | None = None,
    max_header_bytes: int = 16 * 1024,
    backlog: int = 256,
    log_records: tuple[int, float] = (20, 10.0),
    log_level: str = "warning",
):
    """The ``uvicorn.Config`` to serve the labelling app with, bounded against hostile clients.

    Args:
        app: the ASGI app (:func:`create_app`).
        host, port: where to listen (when uvicorn binds the socket itself).

    Keyword Args:
        request_timeout: seconds a connection has to deliver a complete request (head and body),
            from when it opens or its previous response ends; then it is closed (after a random
            50-100 % of it: a flood's connections do not all expire at once). uvicorn itself has
            no such timeout (see ``docs/human.md``, "Under load and hostile clients").
        timeout_keep_alive: seconds an idle kept-alive connection is held after a response (uvicorn's).
        max_connections: open connections at most; beyond it the connection idle longest is closed.
            Default: 2048, or fewer when the file-descriptor soft limit is low: the limit less
            ``2 * backlog`` and 256 for the app's own files (SQLite, frames).
        max_header_bytes: a request head larger than this gets 400 and the connection is closed,
            however the head is split into reads.
        backlog: the listen queue, and how many connections asyncio accepts in one go before the
            cap sees them; the connections closed to make room for them free their descriptors one
            loop turn later, so at most ``max_connections + 2 * backlog`` descriptors are sockets.
        log_records: ``(n, seconds)``: at most n log records per that many seconds
            (:class:`RateLimitFilter`), for uvicorn's and asyncio's loggers.
        log_level: uvicorn's log level.

    Examples:
        >>> from torchrl_annopref.human.app import server_config
        >>> config = server_config(object(), port=0, request_timeout=5.0, max_connections=100)
        >>> config.timeout_keep_alive, config.h11_max_incomplete_event_size, config.http.__name__
        (5, 16384, 'LimitedH11Protocol')
    """
    import uvicorn
    from uvicorn.config import LOGGING_CONFIG

    check_number("request_timeout", request_timeout, 0, low_open=True)
    if max_connections is None:
        soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
        max_connections = 2048 if soft == resource.RLIM_INFINITY else max(16, min(2048, soft - 2 * backlog - 256))
    check_int("max_connections", max_connections)
    log_config = copy.deepcopy(LOGGING_CONFIG)
    log_config["filters"] = {
        "rate_limit": {"()": RateLimitFilter, "max_records": log_records[0], "interval": log_records[1]}
    }
    for handler in log_config["handlers"].values():
        handler["filters"] = ["rate_limit"]
    # asyncio reports accept() failures (out of file descriptors) once per try: thousands a second.
    log_config["loggers"]["asyncio"] = {"handlers": ["default"], "level": "WARNING", "propagate": False}
    return uvicorn.Config(
        app,
        host=host,
        port=port,
        http=_limited_h11_protocol(request_timeout, max_connections, max_header_bytes),
        ws="none",
        timeout_keep_alive=timeout_keep_alive,
        h11_max_incomplete_event_size=max_header_bytes,
        backlog=backlog,
        log_config=log_config,
        log_level=log_level,
    )
