"""The labelling app's guard, before any route runs: security headers on every response, the ``Host``
header (against DNS rebinding), the access token, same-origin strict JSON for state-changing requests,
and the request body's size (the rules are in :mod:`torchrl_annopref.human.app`'s docstring)."""

from __future__ import annotations

import hmac
import json
import math
from urllib.parse import parse_qs, urlsplit

from fastapi.responses import JSONResponse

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


def error_response(status: int, message: str) -> JSONResponse:
    """The app's JSON error, ``{"error": {"status": status, "message": message}}``."""
    return JSONResponse({"error": {"status": status, "message": message}}, status_code=status)


def _host_of(header: str) -> str:
    """The host name of a ``Host`` header, lower-case, without its port (IPv6 keeps its brackets)."""
    header = header.strip().lower()
    if header.startswith("["):
        return header[: header.find("]") + 1] if "]" in header else ""
    return header.split(":")[0]


def check_host_patterns(patterns: list[str]) -> list[str]:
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


class Guard:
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
            return await error_response(
                400,
                f"Host {headers.get('host', '')!r} is not served here (accepted: "
                f"{', '.join(self.allowed_hosts)}); start the app with --allowed-host "
                f"NAME to accept another name.",
            )(scope, receive, send)
        # The page shell and its script/style are the same for everyone and hold no data;
        # everything under /api/ (queries, frames, labels) needs the token.
        public = scope["path"] == "/" or scope["path"].startswith("/static/")
        if self.token is not None and not public and not self._authorised(scope, headers):
            return await error_response(
                401,
                "missing or wrong access token (header 'Authorization: Bearer TOKEN' or query parameter ?token=TOKEN).",
            )(scope, receive, send)
        declared = headers.get("content-length")
        if declared is not None:
            if not declared.isdigit():
                return await error_response(400, "invalid Content-Length.")(scope, receive, send)
            if int(declared) > self.max_body:
                return await error_response(413, f"request body over {self.max_body} bytes.")(scope, receive, send)
        if scope["method"] in _SAFE_METHODS:
            return await self.app(scope, receive, send)
        refusal = _cross_site_refusal(headers)
        if refusal is not None:
            return await error_response(*refusal)(scope, receive, send)
        # Bodies are small: read all of it (at most max_body + 1 bytes) before the app sees any.
        body, more = b"", True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > self.max_body:
                return await error_response(413, f"request body over {self.max_body} bytes.")(scope, receive, send)
        refusal = _json_refusal(body)
        if refusal is not None:
            return await error_response(422, f"invalid request: {refusal}")(scope, receive, send)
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
