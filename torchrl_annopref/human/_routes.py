"""The labelling app's routes (the table in :mod:`torchrl_annopref.human.app`'s docstring) and its JSON errors."""

from __future__ import annotations

import re
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, StrictStr, field_validator
from starlette.exceptions import HTTPException as StarletteHTTPException

from torchrl_annopref.human._guard import error_response
from torchrl_annopref.human.queue import QUERY_ID_RE, QueryClosed, QueryConflict, QueryQueue, parse_preference
from torchrl_annopref.human.render import FrameCache

_LABELLER_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_STATIC = {"app.js": "text/javascript", "app.css": "text/css"}
_READ = ["GET", "HEAD"]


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


def install_error_handlers(app: FastAPI) -> None:
    """Every error the app answers is ``{"error": {"status", "message"}}``: its own, Starlette's and a request
    that fails validation (422, naming the fields)."""
    app.add_exception_handler(ApiError, _api_error)  # type: ignore[arg-type]
    app.add_exception_handler(StarletteHTTPException, _http_error)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]


async def _api_error(request, err: ApiError):
    return error_response(err.status, err.message)


async def _http_error(request, err: StarletteHTTPException):
    return error_response(err.status_code, str(err.detail))


async def _validation_error(request, err: RequestValidationError):
    parts = []
    for e in err.errors():
        where = ".".join(str(p) for p in e.get("loc", ()) if p != "body")
        parts.append(f"{where or 'body'}: {e.get('msg')}")
    return error_response(422, "invalid request: " + "; ".join(parts))


def _static_text(name: str) -> str:
    return (Path(__file__).parent / "static" / name).read_text(encoding="utf-8")


class Routes:
    """The endpoints over one run's queue and its frames; :meth:`register` adds them to an app."""

    def __init__(self, queue: QueryQueue, frames: FrameCache, *, frame_timeout: float):
        self.queue, self.frames, self.frame_timeout = queue, frames, frame_timeout

    def register(self, app: FastAPI) -> None:
        app.api_route("/", methods=_READ, response_class=HTMLResponse)(self.index)
        app.api_route("/static/{name}", methods=_READ)(self.static)
        app.api_route("/api/status", methods=_READ)(self.status)
        app.api_route("/api/next", methods=_READ)(self.next_query)
        app.api_route("/api/queries/{qid}", methods=_READ)(self.get_query)
        app.api_route("/api/queries/{qid}/frames/{seg}/{t}.jpg", methods=_READ)(self.frame)
        app.post("/api/queries/{qid}/label", status_code=201)(self.label)
        app.post("/api/undo")(self.undo)

    # -- helpers -----------------------------------------------------------------------------
    def _query(self, qid: str) -> dict:
        if not QUERY_ID_RE.match(qid):
            raise ApiError(404, "unknown query id (ids are 32 hex digits).")
        query = self.queue.get(qid)
        if query is None:
            raise ApiError(404, f"unknown query id {qid}.")
        return query

    @staticmethod
    def _labeller(request: Request) -> str:
        labeller = request.headers.get("x-labeller", "anonymous")
        if not _LABELLER_RE.match(labeller):
            raise ApiError(400, "X-Labeller must be 1-64 characters of letters, digits, '_' or '-'.")
        return labeller

    def _describe(self, query: dict) -> dict:
        qid, T = query["qid"], query["length"]
        label = query["label"]
        return {
            "id": qid,
            "index": query["index"],
            "length": T,
            "fps": query["render"].get("fps", 20.0),
            "env_name": query["render"].get("env_name"),
            "frames_ready": self.frames.ready(qid, T),
            "render_error": self.frames.error(qid),
            "proposals": query["proposals"],
            "label": None if label is None else label.as_json(),
        }

    def _status(self) -> dict:
        return {**self.queue.counts(), "finished": self.queue.run_state()["finished"]}

    # -- the endpoints -----------------------------------------------------------------------
    def index(self):
        return HTMLResponse(_static_text("index.html"), headers={"Cache-Control": "no-store"})

    def static(self, name: str):
        if name not in _STATIC:  # a fixed allow-list: no user string reaches a path
            raise ApiError(404, "no such file.")
        return HTMLResponse(_static_text(name), media_type=_STATIC[name], headers={"Cache-Control": "no-store"})

    def status(self):
        return self._status()

    def next_query(self, request: Request, after: str | None = None):
        qid = self.queue.next_pending(after)  # "after" lets a tab move past a query without answering it
        counts = self._status()
        query = None if qid is None else self.queue.get(qid)
        if query is None:  # none pending (or it was removed since)
            return {"query": None, "status": counts}
        if request.method == "GET":  # the page shows what it gets: the answer's time starts here
            self.queue.mark_shown(query["qid"], self._labeller(request))
        self.frames.request(query["qid"])
        return {"query": self._describe(query), "status": counts}

    def get_query(self, qid: str):
        return self._describe(self._query(qid))

    def frame(self, qid: str, seg: int, t: int):
        query = self._query(qid)
        if seg not in (0, 1):
            raise ApiError(404, "segment must be 0 or 1.")
        if not 0 <= t < query["length"]:
            raise ApiError(404, f"step must be in [0, {query['length']}).")
        try:
            path = self.frames.frame_path(qid, seg, t, timeout=self.frame_timeout)
        except TimeoutError as err:
            raise ApiError(503, str(err)) from None
        except RuntimeError as err:
            raise ApiError(500, str(err)) from None
        return FileResponse(path, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=86400"})

    def label(self, qid: str, body: LabelIn, request: Request):
        labeller = self._labeller(request)
        if not QUERY_ID_RE.match(qid):
            raise ApiError(404, "unknown query id (ids are 32 hex digits).")
        try:
            choice = parse_preference(body.preference)
        except ValueError as err:
            raise ApiError(400, str(err)) from None
        # add_label checks the id and the mask lengths itself: no need to load the query's tensors here
        try:
            stored = self.queue.add_label(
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
        answer = {"label": stored.as_json(), "status": self._status()}
        # The same answer already stored (its first reply was lost): saved, not a conflict.
        return JSONResponse(answer, status_code=200) if stored.repeated else answer

    def undo(self, request: Request):
        labeller = self._labeller(request)
        try:
            undone = self.queue.undo_last(labeller)
        except LookupError as err:
            raise ApiError(404, str(err)) from None
        except QueryConflict as err:
            raise ApiError(409, str(err)) from None
        return {"undone": undone.as_json(), "status": self._status()}
