"""A real uvicorn server of the labelling app for tests that need sockets (browsers, hostile connections)."""

from __future__ import annotations

import contextlib
import threading
import time


@contextlib.contextmanager
def live_server(app, **config):
    """Serves ``app`` as the command line does (``server_config``, any of its options) on a free port of
    127.0.0.1 in a thread; yields ``(port, server)`` and stops it on exit."""
    import uvicorn

    from torchrl_annopref.human.app import server_config

    cfg = server_config(app, port=0, **config)
    sock = cfg.bind_socket()
    server = uvicorn.Server(cfg)
    th = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    th.start()
    deadline = time.time() + 10
    while not server.started and time.time() < deadline:
        time.sleep(0.01)
    assert server.started, "uvicorn did not start"
    try:
        yield sock.getsockname()[1], server
    finally:
        server.should_exit = True
        th.join(10)
