"""The labelling app's server: uvicorn configured against hostile clients (a deadline for each request, a cap
on open connections, a bound on the request head) and a rate-limited log."""

from __future__ import annotations

import asyncio
import copy
import gc
import logging
import random
import resource
import threading
import time

from torchrl_annopref import _compat
from torchrl_annopref._utils import check_int, check_number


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
    limits = _ConnectionLimits(request_timeout, max_connections, max_header_bytes)
    return type("LimitedH11Protocol", (_LimitedConnections, _compat.uvicorn_h11_protocol()), {"limits": limits})


class _ConnectionLimits:
    """The bounds of one server, and its connections owing a request with their deadline timers, oldest first."""

    def __init__(self, request_timeout: float, max_connections: int, max_header_bytes: int):
        self.request_timeout = request_timeout
        self.max_connections = max_connections
        self.max_header_bytes = max_header_bytes
        self.fresh: dict = {}  # new connections, owing their first request -> deadline timer
        self.kept: dict = {}  # kept-alive connections, owing their next one -> deadline timer

    def victim(self):
        """The connection to close to make room: the oldest that never completed a request, else the one kept
        alive longest; None if every open connection is busy with a request."""
        return next(iter(self.fresh), None) or next(iter(self.kept), None)

    def arm(self, connection, answered: bool) -> None:
        """Starts ``connection``'s deadline for its next request (a random 50-100 % of ``request_timeout``)."""
        self.disarm(connection)
        delay = self.request_timeout * random.uniform(0.5, 1.0)
        timer = asyncio.get_running_loop().call_later(delay, connection._timed_out)
        (self.kept if answered else self.fresh)[connection] = timer

    def disarm(self, connection) -> None:
        timer = self.fresh.pop(connection, None) or self.kept.pop(connection, None)
        if timer is not None:
            timer.cancel()


class _LimitedConnections:
    """The overrides of uvicorn's h11 protocol that :func:`_limited_h11_protocol` mixes in; ``limits`` is its
    server's :class:`_ConnectionLimits`. uvicorn's own members are reached through ``_compat``."""

    limits: _ConnectionLimits

    def connection_made(self, transport):
        super().connection_made(transport)
        self._own_transport, self._answered = transport, False
        limits = self.limits
        if len(_compat.open_connections(self)) > limits.max_connections:
            victim = limits.victim()
            if victim is None:  # every open connection is busy with a request: refuse this one
                _compat.open_connections(self).discard(self)
                transport.abort()
                _log.warning("connection limit (%d) reached, all busy: refused a connection", limits.max_connections)
                return
            _log.warning(
                "connection limit (%d) reached: closed a connection waiting for a request", limits.max_connections
            )
            victim._close()
        limits.arm(self, self._answered)

    def _close(self):
        self.limits.disarm(self)
        _compat.open_connections(self).discard(self)  # counted out now, not when the loop calls connection_lost
        self._own_transport.abort()

    def _timed_out(self):
        _log.info(
            "closed a connection that sent no complete request in time (%.3g s at most)", self.limits.request_timeout
        )
        self._close()

    def data_received(self, data):
        if _compat.awaiting_request(self) and self._head_too_large(data):
            bound = self.limits.max_header_bytes
            _log.info("refused a request head over %d bytes", bound)
            body = b'{"error": {"status": 400, "message": "' + f"request head over {bound} bytes.".encode() + b'"}}'
            self._own_transport.write(
                b"HTTP/1.1 400 Bad Request\r\ncontent-type: application/json\r\n"
                b"connection: close\r\ncontent-length: %d\r\n\r\n" % len(body) + body
            )
            self._close()
            return
        super().data_received(data)
        if _compat.request_received(self):  # the whole request is in: the app has it now
            self.limits.disarm(self)

    def _head_too_large(self, data: bytes) -> bool:
        """Counts the bytes of the head being received; True once they pass the bound."""
        seen = getattr(self, "_head", b"") + data
        end = seen.find(b"\r\n\r\n")
        if end >= 0:
            self._head = b""  # the head is complete; its body, and the next request, are not counted
            return end + 4 > self.limits.max_header_bytes
        self._head = seen
        return len(seen) > self.limits.max_header_bytes

    def on_response_complete(self):
        super().on_response_complete()
        self._answered = True
        if not self._own_transport.is_closing() and not _compat.request_received(self):
            self.limits.arm(self, self._answered)  # waiting for the next request on a kept-alive connection

    def connection_lost(self, exc):
        self.limits.disarm(self)
        super().connection_lost(exc)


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
