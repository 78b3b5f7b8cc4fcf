"""The labelling app against hostile clients: cross-site writes, security headers, idle and
half-open connections against a real uvicorn server, log floods, and the command line's refusals."""

import http.client
import json
import logging
import socket
import time

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httpx")
pytest.importorskip("uvicorn")
from fastapi.testclient import TestClient

from human_server import live_server
from tests.test_human_api import error_of
from torchrl_annopref.human import QueryQueue, create_app
from torchrl_annopref.human.app import SECURITY_HEADERS, RateLimitFilter, server_config
from torchrl_annopref.human.testing import FakeRenderer, random_pending_queries


@pytest.fixture
def queue(tmp_path):
    return QueryQueue(tmp_path / "run", env_name="walker-walk")


@pytest.fixture
def qids(queue):
    return queue.publish(random_pending_queries(3))


# -- cross-site requests ---------------------------------------------------------------------
FOREIGN = "http://evil.example"
# What a page on another origin can make a browser send: a plain form (urlencoded, multipart or
# text/plain, no custom header), or JSON carrying the foreign Origin (or Referer), and no body type.
ATTACKS = {
    "form": dict(
        content=b"preference=left", headers={"Content-Type": "application/x-www-form-urlencoded", "Origin": FOREIGN}
    ),
    "form, no Origin": dict(content=b"preference=left", headers={"Content-Type": "application/x-www-form-urlencoded"}),
    "text/plain with JSON": dict(
        content=b'{"preference": "left"}', headers={"Content-Type": "text/plain", "Origin": FOREIGN}
    ),
    "text/plain, no Origin": dict(content=b'{"preference": "left"}', headers={"Content-Type": "text/plain"}),
    "multipart": dict(
        content=b'--b\r\nContent-Disposition: form-data; name="preference"\r\n\r\nleft\r\n--b--\r\n',
        headers={"Content-Type": "multipart/form-data; boundary=b"},
    ),
    "no Content-Type": dict(content=b'{"preference": "left"}', headers={}),
    "JSON, foreign Origin": dict(json={"preference": "left"}, headers={"Origin": FOREIGN}),
    "JSON, Origin null": dict(json={"preference": "left"}, headers={"Origin": "null"}),
    "JSON, Origin another port": dict(json={"preference": "left"}, headers={"Origin": "http://testserver:9999"}),
    "JSON, foreign Referer": dict(json={"preference": "left"}, headers={"Referer": FOREIGN + "/page.html"}),
}


@pytest.mark.parametrize("endpoint", ["label", "undo"])
@pytest.mark.parametrize("attack", list(ATTACKS))
def test_cross_site_writes_are_refused(queue, qids, endpoint, attack):
    queue.add_label(qids[0], "left", labeller="anonymous")  # what a forged undo would withdraw
    app = create_app(queue, renderer=FakeRenderer(), prerender=0)
    path = f"/api/queries/{qids[1]}/label" if endpoint == "label" else "/api/undo"
    with TestClient(app) as c:
        r = c.post(path, **ATTACKS[attack])
    assert r.status_code == (
        403 if "Origin" in ATTACKS[attack]["headers"] or "Referer" in ATTACKS[attack]["headers"] else 415
    ), r.text
    message = error_of(r)
    assert ("cross-origin" in message) if r.status_code == 403 else ("application/json" in message)
    assert queue.label(qids[0]).choice == "left" and queue.label(qids[1]) is None  # nothing changed


def test_cross_site_refusal_messages(queue, qids):
    app = create_app(queue, renderer=FakeRenderer(), prerender=0)
    with TestClient(app) as c:
        r = c.post("/api/undo", content=b"x=1", headers={"Content-Type": "application/x-www-form-urlencoded"})
        assert error_of(r) == (
            "state-changing requests must have Content-Type: application/json "
            "(got 'application/x-www-form-urlencoded')."
        )
        r = c.post("/api/undo", json={}, headers={"Origin": FOREIGN})
        assert error_of(r) == (
            "cross-origin request refused: Origin 'http://evil.example' is not this app (Host 'testserver')."
        )
        # a right Origin is enough: the Referer is not consulted then
        r = c.post("/api/undo", json={}, headers={"Origin": "http://testserver", "Referer": FOREIGN})
        assert r.status_code == 404, r.text  # past the guard: there is simply nothing to undo


@pytest.mark.parametrize(
    "headers",
    [
        {},
        {"Origin": "http://testserver"},
        {"Origin": "https://testserver"},
        {"Referer": "http://testserver/?token=x"},
        {"Origin": "http://TestServer"},
    ],
)
def test_same_origin_json_writes_pass(queue, qids, headers):
    app = create_app(queue, renderer=FakeRenderer(), prerender=0)
    with TestClient(app) as c:
        r = c.post(f"/api/queries/{qids[0]}/label", json={"preference": "right"}, headers=headers)
        assert r.status_code == 201, r.text
        r = c.post("/api/undo", content=b"{}", headers={"Content-Type": "application/json; charset=utf-8", **headers})
        assert r.status_code == 200 and r.json()["undone"]["query_id"] == qids[0]


# -- security headers --------------------------------------------------------------------------
def test_security_headers_on_every_response(queue, qids):
    expected = {k.decode(): v.decode() for k, v in SECURITY_HEADERS}
    assert expected["x-frame-options"] == "DENY" and expected["x-content-type-options"] == "nosniff"
    assert "frame-ancestors 'none'" in expected["content-security-policy"]
    app = create_app(queue, renderer=FakeRenderer(), prerender=0, max_body=100)
    locked = create_app(queue, renderer=FakeRenderer(), prerender=0, token="s3cret")
    with TestClient(app) as c, TestClient(locked) as t:
        responses = {
            "page": c.get("/"),
            "script": c.get("/static/app.js"),
            "status": c.get("/api/status"),
            "frame": c.get(f"/api/queries/{qids[0]}/frames/0/0.jpg"),
            "404": c.get("/api/queries/" + "0" * 32),
            "422": c.post(f"/api/queries/{qids[0]}/label", json={"preference": True}),
            "413": c.post(f"/api/queries/{qids[0]}/label", json={"preference": "left" * 50}),
            "415": c.post("/api/undo"),
            "403": c.post("/api/undo", json={}, headers={"Origin": FOREIGN}),
            "400 Host": c.get("/api/status", headers={"Host": "evil.example"}),
            "401": t.get("/api/status"),
            "201": c.post(f"/api/queries/{qids[1]}/label", json={"preference": "left"}),
        }
    for name, r in responses.items():
        got = {k: r.headers.get(k) for k in expected}
        assert got == expected, (name, r.status_code, got)
    assert [r.status_code for r in responses.values()] == [200, 200, 200, 200, 404, 422, 413, 415, 403, 400, 401, 201]


def test_page_has_nothing_the_csp_would_block():
    """The policy allows only same-origin files: the page must have no inline script, style or handler."""
    import re
    from pathlib import Path

    html = (Path(create_app.__code__.co_filename).parent / "static" / "index.html").read_text()
    assert re.findall(r"<script\b[^>]*>", html) == ['<script src="static/app.js">']
    assert "<style" not in html and " style=" not in html and not re.search(r"\son[a-z]+=", html)
    assert re.findall(r'(?:src|href)="([^"]+)"', html) == ["static/app.css", "static/app.js"]


# -- hostile connections against a real server -----------------------------------------------
def open_idle(port, n, send=b""):
    socks = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port))
        if send:
            s.sendall(send)
        socks.append(s)
    return socks


def closed_by_server(socks) -> int:
    n = 0
    for s in socks:
        s.setblocking(False)
        try:
            while True:
                if not s.recv(65536):
                    n += 1
                    break
        except BlockingIOError:
            pass
        except ConnectionResetError:
            n += 1
    return n


def timed_label(port, qid) -> tuple[int, float]:
    t0 = time.perf_counter()
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    c.request(
        "POST",
        f"/api/queries/{qid}/label",
        body=json.dumps({"preference": "left"}),
        headers={"Content-Type": "application/json", "Host": "localhost"},
    )
    r = c.getresponse()
    r.read()
    c.close()
    return r.status, time.perf_counter() - t0


PARTIAL_HEAD = b"GET /api/status HTTP/1.1\r\nHost: localhost\r\n"
PARTIAL_BODY = (
    b"POST /api/undo HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{"
)


def test_idle_and_half_open_connections_are_closed_after_the_request_timeout(queue, qids):
    app = create_app(queue, renderer=FakeRenderer(), prerender=0)
    with live_server(app, request_timeout=1.0, timeout_keep_alive=60) as (port, _):
        kept_alive = open_idle(port, 5, b"GET /api/status HTTP/1.1\r\nHost: localhost\r\n\r\n")
        time.sleep(0.2)
        for s in kept_alive:  # answered; now a partial next request on the kept-alive connection
            assert s.recv(65536).startswith(b"HTTP/1.1 200")
            s.sendall(b"GET /api/status HTTP/1.1\r\n")
        groups = {
            "nothing": open_idle(port, 5),
            "partial head": open_idle(port, 5, PARTIAL_HEAD),
            "partial body": open_idle(port, 5, PARTIAL_BODY),
            "kept alive, partial head": kept_alive,
        }
        time.sleep(0.25)  # each is closed after a random 0.5-1.0 s: none yet
        assert {g: closed_by_server(s) for g, s in groups.items()} == dict.fromkeys(groups, 0)
        time.sleep(1.3)
        assert {g: closed_by_server(s) for g, s in groups.items()} == dict.fromkeys(groups, 5)
        assert timed_label(port, qids[0])[0] == 201
        for socks in groups.values():
            [s.close() for s in socks]


def test_label_answered_while_idle_connections_flood_past_the_cap(queue, qids):
    """200 idle connections (half send nothing, half a partial request) against a cap of 100: the
    oldest that never sent a request are closed, so the open count stays bounded, and a labeller's
    kept-alive connection (a tab that has been answered before) survives and gets its label in."""
    app = create_app(queue, renderer=FakeRenderer(), prerender=0)
    with live_server(app, max_connections=100) as (port, _):
        tab = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        tab.request("GET", "/api/status", headers={"Host": "localhost"})
        assert tab.getresponse().read() and tab.sock is not None
        idle = open_idle(port, 100) + open_idle(port, 100, PARTIAL_HEAD)
        deadline = time.time() + 10
        while closed_by_server(idle) < 101 and time.time() < deadline:  # closed ones stay counted
            time.sleep(0.05)
        time.sleep(0.2)
        t0 = time.perf_counter()
        tab.request(
            "POST",
            f"/api/queries/{qids[0]}/label",
            body=json.dumps({"preference": "left"}),
            headers={"Content-Type": "application/json", "Host": "localhost"},
        )
        status, seconds = tab.getresponse().status, time.perf_counter() - t0
        assert status == 201 and seconds < 2.0, (status, seconds)  # ~30 ms on the project's 2-core box
        assert closed_by_server(idle) == 101  # 201 connections, cap 100: the oldest idle ones went
        assert closed_by_server(idle[:101]) == 101 and closed_by_server(idle[101:]) == 0
        [s.close() for s in idle]
        tab.close()
    limiter = next(f for f in logging.getLogger("uvicorn").handlers[0].filters if isinstance(f, RateLimitFilter))
    assert limiter.dropped >= 101 - limiter.max_records  # one warning per eviction, the rest dropped


@pytest.mark.slow
def test_labels_get_in_with_1000_idle_connections(tmp_path):
    """The benchmark at full size (about 80 s): 1,000 idle connections held open, kept so by
    reopening what the server closes; 4 labellers at one answer per second each get every label in
    without a freeze. The p99 goal is a speed figure and is measured by the benchmark itself
    (docs/benchmarks.md), not asserted here: a shared CI box moves it past any fixed bound."""
    from benchmarks.bench_human_load import run_benchmark

    result = run_benchmark(tmp_path, labellers=4, idle=1000, seconds=10.0, rounds=2, pause=1.0)
    idle = result["with idle"]
    assert idle["errors"] == 0 and idle["held"] >= 990 and idle["reopened"] > 0, idle
    assert idle["labels"] >= 0.8 * result["no idle"]["labels"], result
    assert idle["max_ms"] < 2000, result  # a freeze (the descriptor exhaustion this guards) stalls for good


# -- the log under a flood ---------------------------------------------------------------------
def test_rate_limit_filter_windows_and_report():
    clock = [0.0]
    limit = RateLimitFilter(max_records=3, interval=1.0, clock=lambda: clock[0])

    def record(msg):
        return logging.LogRecord("uvicorn.error", logging.WARNING, "", 0, msg, None, None)

    passed = []
    for i in range(10):  # 10 in the first window: 3 pass
        r = record(f"a{i}")
        if limit.filter(r):
            passed.append(r.getMessage())
    clock[0] = 0.99
    assert not limit.filter(record("still the first window"))
    clock[0] = 1.0
    r = record("b")
    assert limit.filter(r) and r.getMessage() == "b [8 earlier log records dropped by the rate limit]"
    r = record("c")
    assert limit.filter(r) and r.getMessage() == "c"  # reported once
    assert passed == ["a0", "a1", "a2"] and limit.dropped == 8
    with pytest.raises(ValueError, match="max_records"):
        RateLimitFilter(max_records=0)


def test_server_log_config_limits_uvicorn_and_asyncio(queue):
    import logging.config

    config = server_config(create_app(queue, renderer=FakeRenderer(), prerender=0), log_records=(5, 60.0))
    assert config.log_config["loggers"]["asyncio"]["handlers"] == ["default"]
    # what asyncio logs when accept() runs out of file descriptors, thousands of times a second
    handler = logging.getLogger("asyncio").handlers[0]
    limiter = next(f for f in handler.filters if isinstance(f, RateLimitFilter))
    assert logging.getLogger("uvicorn").handlers[0].filters == [limiter]
    assert [
        limiter.filter(
            logging.LogRecord("asyncio", logging.ERROR, "", 0, "socket.accept() out of system resource", None, None)
        )
        for _ in range(1000)
    ].count(True) == 5
    logging.config.dictConfig(
        {"version": 1, "disable_existing_loggers": False, "loggers": {"asyncio": {"handlers": [], "propagate": True}}}
    )


# -- the command line --------------------------------------------------------------------------
def run_cli(monkeypatch, capsys, *args):
    """main() up to serving: returns (stderr, the app it would serve, the port it bound)."""
    from torchrl_annopref.human import app as app_module
    from torchrl_annopref.human.__main__ import main

    served = {}

    def fake_run(config, sockets=None):
        served["app"], served["port"] = config.app, sockets[0].getsockname()[1]
        sockets[0].close()

    monkeypatch.setattr(app_module, "run_server", fake_run)
    assert (
        main([*args, "--renderer", "torchrl_annopref.human.testing:FakeRenderer", "--prerender", "0", "--port", "0"])
        == 0
    )
    return capsys.readouterr().err, served["app"], served["port"]


@pytest.mark.parametrize("port", ["99999", "-1", "http"])
def test_cli_port_out_of_range_is_a_usage_error(tmp_path, capsys, port):
    from torchrl_annopref.human.__main__ import main

    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path), "--port", port])
    assert exc.value.code == 2
    assert (
        f"argument --port: must be an integer in 1-65535, or 0 for any free port (got '{port}')"
        in capsys.readouterr().err
    )


def test_cli_allow_no_token_warns_and_keeps_the_host_guard(tmp_path, monkeypatch, capsys):
    QueryQueue(tmp_path, env_name="walker-walk").publish(random_pending_queries(1))
    err, app, port = run_cli(
        monkeypatch,
        capsys,
        str(tmp_path),
        "--host",
        "0.0.0.0",
        "--allow-no-token",
        "--allowed-host",
        "labelling.example",
    )
    assert "WARNING: serving 0.0.0.0 without a token" in err
    hostname = socket.gethostname()
    assert (
        f"at http://{hostname}:{port}/ (listening on every address; on this machine http://localhost:{port}/)" in err
        and "0.0.0.0" not in err.split("at http")[1]
        and port > 0
    )
    with TestClient(app) as c:
        for host, status in [
            ("evil.example", 400),
            (f"{hostname}:{port}", 200),
            (f"localhost:{port}", 200),
            ("labelling.example", 200),
            ("127.0.0.1", 200),
        ]:
            assert c.get("/api/status", headers={"Host": host}).status_code == status, host


def test_cli_refuses_a_malformed_allowed_host(tmp_path, capsys):
    from torchrl_annopref.human.__main__ import main

    with pytest.raises(SystemExit):
        main(
            [
                str(tmp_path),
                "--allowed-host",
                "lab*.example",
                "--renderer",
                "torchrl_annopref.human.testing:FakeRenderer",
            ]
        )
    assert "--allowed-host 'lab*.example' is not a host name, '*.domain' or '*'" in capsys.readouterr().err


def test_cli_loopback_url_and_token(tmp_path, monkeypatch, capsys):
    err, app, port = run_cli(monkeypatch, capsys, str(tmp_path), "--token", "t0k")
    assert err.strip().endswith(f"at http://localhost:{port}/?token=t0k") and "WARNING" not in err
    with TestClient(app) as c:
        assert c.get("/api/status?token=t0k", headers={"Host": "evil.example"}).status_code == 400
        assert c.get("/api/status?token=t0k", headers={"Host": f"localhost:{port}"}).status_code == 200


def test_run_server_freezes_the_collector_before_serving(monkeypatch):
    """Without gc.freeze() a full collection over torch's objects paused the server 200-350 ms."""
    import gc

    import uvicorn

    from torchrl_annopref.human.app import run_server

    calls = []
    monkeypatch.setattr(gc, "collect", lambda *a: calls.append("collect"))
    monkeypatch.setattr(gc, "freeze", lambda: calls.append("freeze"))
    monkeypatch.setattr(uvicorn.Server, "run", lambda self, sockets=None: calls.append(("run", sockets)))
    run_server(uvicorn.Config(object()), sockets=["sock"])
    assert calls == ["collect", "freeze", ("run", ["sock"])]
