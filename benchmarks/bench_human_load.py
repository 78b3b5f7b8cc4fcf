"""The labelling app under load: labels/s and label-POST latency with and without idle connections.

    python benchmarks/bench_human_load.py [--labellers 4] [--idle 1000] [--idle-mode mixed] [--seconds 5]
                                          [--rounds 2] [--pause 0] [--tmpfs] [--plain-uvicorn]
                                          [--server-fd-limit N] [--max-connections N]

Three processes, so that neither client disturbs the other's timing nor shares its file descriptors:

1. the server: the app (a fake renderer: no frame is requested) on a temporary run directory with
   published queries, served as ``python -m torchrl_annopref.human`` serves it (``server_config``:
   request deadline, connection cap, rate-limited log; ``run_server``: garbage collector frozen
   after start-up), or with ``--plain-uvicorn`` as it was served before (uvicorn's defaults);
2. the idle holder: opens ``--idle`` connections that send nothing, a partial request head, or a
   request head whose body never comes (``--idle-mode mixed`` rotates the three), and reopens each
   one the server closes, so that number stays held open (a slowloris client);
3. this process: ``--labellers`` threads, each a browser tab on its own keep-alive connection with
   its own queries, answering one (the timed ``POST /api/queries/{id}/label``) and then asking for
   the next (``GET /api/next``, as the page does), then waiting ``--pause`` seconds (0: as fast as
   the server answers, which saturates it; a person takes seconds per query).

Phases without and with the idle connections alternate (``--rounds`` of each, ``--seconds`` each) and
are printed side by side: labels/s, p50/p99 of the label POST, failed requests, idle connections
held, and the server's open file descriptors, RSS and log bytes at the end of the phase. The run
directory is on the default temporary directory (a real disk: each label is an fsync'ed SQLite
commit), or on ``/dev/shm`` with ``--tmpfs`` (the server's own cost alone).
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import resource
import selectors
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

IDLE_PAYLOADS = {
    "nothing": b"",
    "head": b"GET /api/status HTTP/1.1\r\nHost: localhost\r\n",
    "body": b"POST /api/undo HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\n"
    b"Content-Length: 64\r\n\r\n{",
}


def _raise_fd_limit():
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))


# -- process 1: the server ----------------------------------------------------------------------------
def serve(
    run_dir: str, port_file: str, plain: bool, fd_limit: int | None, max_connections: int | None, request_timeout: float
) -> None:
    if fd_limit:
        resource.setrlimit(resource.RLIMIT_NOFILE, (fd_limit, resource.getrlimit(resource.RLIMIT_NOFILE)[1]))
    else:
        _raise_fd_limit()  # as the command line does
    import torch
    import uvicorn

    torch.set_num_threads(1)
    from torchrl_annopref.human import create_app
    from torchrl_annopref.human.app import run_server, server_config
    from torchrl_annopref.human.testing import FakeRenderer

    app = create_app(run_dir, renderer=FakeRenderer(), prerender=0)
    if plain:
        config = uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning")
    else:
        config = server_config(app, port=0, max_connections=max_connections, request_timeout=request_timeout)
    sock = config.bind_socket()
    Path(port_file).write_text(str(sock.getsockname()[1]))
    if plain:
        uvicorn.Server(config).run(sockets=[sock])
    else:
        run_server(config, sockets=[sock])


# -- process 2: the idle connections ------------------------------------------------------------------
def hold(port: int, count: int, mode: str) -> None:
    """Holds ``count`` connections open until stdin closes, reopening each one the server closes;
    prints ``ready`` once all are open, then a JSON line of what it saw."""
    _raise_fd_limit()
    kinds = list(IDLE_PAYLOADS) if mode == "mixed" else [mode]
    sel = selectors.DefaultSelector()
    stats = {"reopened": 0, "failed_connects": 0, "samples": []}

    def open_one(i: int) -> None:
        while True:
            s = socket.socket()
            try:
                s.connect(("127.0.0.1", port))
                s.sendall(IDLE_PAYLOADS[kinds[i % len(kinds)]])
                break
            except OSError:
                s.close()
                stats["failed_connects"] += 1
                time.sleep(0.01)
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ, i)

    for i in range(count):
        open_one(i)
    print("ready", flush=True)
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    next_sample = time.monotonic()
    while not stop.is_set():
        for key, _ in sel.select(timeout=0.05):
            try:
                data = key.fileobj.recv(65536)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                data = b""
            if not data:  # closed by the server: open another, so `count` stay held
                sel.unregister(key.fileobj)
                key.fileobj.close()
                stats["reopened"] += 1
                open_one(key.data)
        if time.monotonic() >= next_sample:
            stats["samples"].append(len(sel.get_map()))
            next_sample += 0.1
    samples = stats.pop("samples") or [0]
    print(json.dumps({**stats, "held_min": min(samples), "held_mean": statistics.fmean(samples)}), flush=True)


# -- process 3: the labellers --------------------------------------------------------------------------
def _labeller(port: int, qids: list[str], deadline: float, pause: float, out: dict) -> None:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    headers = {"Content-Type": "application/json", "Host": "localhost", "X-Labeller": f"tab-{id(out)}"}
    body = json.dumps({"preference": "left"})
    for qid in qids:
        if time.perf_counter() >= deadline:
            return
        t0 = time.perf_counter()
        try:
            conn.request("POST", f"/api/queries/{qid}/label", body=body, headers=headers)
            r = conn.getresponse()
            r.read()
            if r.status != 201:
                out["errors"].append(f"label {r.status}")
                continue
            out["latency"].append(time.perf_counter() - t0)
            out["at"].append(t0)
            conn.request("GET", f"/api/next?after={qid}", headers=headers)
            r = conn.getresponse()
            r.read()
            if r.status != 200:
                out["errors"].append(f"next {r.status}")
            if pause:
                time.sleep(pause)
        except (OSError, http.client.HTTPException) as err:
            out["errors"].append(type(err).__name__)
            conn.close()  # reconnects on the next request
    out["ran_out"] = True


def _proc_stats(pid: int) -> dict:
    rss = 0
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1]) / 1024
    return {"server_fds": len(os.listdir(f"/proc/{pid}/fd")), "server_rss_mib": rss}


def run_benchmark(
    workdir,
    *,
    labellers: int = 4,
    idle: int = 1000,
    seconds: float = 5.0,
    rounds: int = 2,
    idle_mode: str = "mixed",
    pause: float = 0.0,
    queries: int | None = None,
    plain: bool = False,
    server_fd_limit: int | None = None,
    max_connections: int | None = None,
    request_timeout: float = 10.0,
    expected_rate: float = 50.0,
) -> dict:
    """Runs the phases; returns ``{"no idle": stats, "with idle": stats}`` (see the module docstring).

    ``queries`` defaults to what ``expected_rate`` labels/s would use up, with room to spare.
    """
    workdir = Path(workdir)
    queries = queries or int(expected_rate * seconds * rounds * 2 * 1.5) + 100 * labellers
    qids = _publish(workdir / "run", queries)
    log = open(workdir / "server.log", "wb")
    port_file = workdir / "port"
    server = subprocess.Popen(
        [sys.executable, __file__, "--serve", str(workdir / "run"), str(port_file), str(int(plain))]
        + [str(server_fd_limit or 0), str(max_connections or 0), str(request_timeout)],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        port = _wait_until_serving(server, port_file, timeout=60)
        per_labeller = [qids[i::labellers] for i in range(labellers)]
        results = {"no idle": [], "with idle": []}
        for _ in range(rounds):
            for phase in results:
                holder = _hold_idle(server.pid, port, idle, idle_mode) if phase == "with idle" else None
                stats = _label_phase(port, per_labeller, seconds, pause)
                stats.update(_proc_stats(server.pid), log_bytes=os.path.getsize(workdir / "server.log"))
                if holder is not None:
                    stats.update(json.loads(holder.communicate(input="", timeout=60)[0]))
                results[phase].append(stats)
        return {phase: _summary(rs) for phase, rs in results.items()}
    finally:
        server.terminate()
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:  # a frozen server (--plain-uvicorn out of descriptors)
            server.kill()
            server.wait()
        log.close()


def _wait_until_serving(server: subprocess.Popen, port_file: Path, timeout: float) -> int:
    """The server's port, once it answers ``GET /api/status`` (its socket is bound before it listens: a fixed
    wait after the port file lost the first phase's requests to refused connections on a loaded machine)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise RuntimeError(f"the app's server exited with {server.returncode} before serving (server.log)")
        if port_file.exists() and port_file.read_text():
            conn = http.client.HTTPConnection("127.0.0.1", int(port_file.read_text()), timeout=1)
            try:
                conn.request("GET", "/api/status", headers={"Host": "localhost"})
                if conn.getresponse().status == 200:
                    return int(port_file.read_text())
            except OSError:
                pass  # not listening yet
            finally:
                conn.close()
        time.sleep(0.05)
    raise RuntimeError(f"the app's server did not answer GET /api/status within {timeout:.0f} s (server.log)")


def _publish(run_dir: Path, queries: int) -> list[str]:
    """Publishes ``queries`` pending queries (fake segments) in a new queue at ``run_dir``; returns their ids."""
    from torchrl_annopref.human import QueryQueue
    from torchrl_annopref.human.testing import random_pending_queries

    queue = QueryQueue(run_dir, env_name="walker-walk")
    qids = []
    while len(qids) < queries:  # in chunks: one TensorDict of all of them would be large
        qids += queue.publish(random_pending_queries(min(1000, queries - len(qids)), seed=len(qids)))
    return qids


def _hold_idle(server_pid: int, port: int, idle: int, idle_mode: str) -> subprocess.Popen:
    """Starts the idle holder (process 2) and waits until the server holds its connections."""
    holder = subprocess.Popen(
        [sys.executable, __file__, "--hold", str(port), str(idle), idle_mode],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout.readline().strip() == "ready"
    # connected on the client's side; wait until the server has accepted them too
    # (all of them, or as many as its cap keeps: the count stops growing)
    seen, steady, wait_until = -1, 0, time.time() + 30
    while steady < 5 and time.time() < wait_until:
        fds = _proc_stats(server_pid)["server_fds"]
        if fds >= idle:
            break
        seen, steady = fds, steady + 1 if fds == seen else 0
        time.sleep(0.1)
    time.sleep(0.5)
    return holder


def _label_phase(port: int, per_labeller: list[list[str]], seconds: float, pause: float) -> dict:
    """One phase: a labeller thread per list of ``per_labeller`` for ``seconds``; drops the queries each answered
    from its list (later phases answer the ones after them) and returns what they saw."""
    outs = [{"latency": [], "at": [], "errors": [], "ran_out": False} for _ in per_labeller]
    end = time.perf_counter() + seconds
    threads = [
        threading.Thread(target=_labeller, args=(port, qids, end, pause, out)) for qids, out in zip(per_labeller, outs)
    ]
    t0 = time.perf_counter()
    [t.start() for t in threads]
    [t.join() for t in threads]
    elapsed = time.perf_counter() - t0
    for i, out in enumerate(outs):
        per_labeller[i] = per_labeller[i][len(out["latency"]) + len(out["errors"]) :]
    slowest = sorted(((x, at - t0) for o in outs for x, at in zip(o["latency"], o["at"])), reverse=True)
    return {
        "latency": [x for o in outs for x in o["latency"]],
        "slowest": slowest[:5],
        "errors": [x for o in outs for x in o["errors"]],
        "ran_out": any(o["ran_out"] for o in outs),
        "seconds": elapsed,
    }


def _summary(rounds: list[dict]) -> dict:
    lat = sorted(x for r in rounds for x in r["latency"])

    def q(p):
        return 1e3 * lat[min(len(lat) - 1, int(p * len(lat)))] if lat else float("nan")

    return {
        "labels_per_s": len(lat) / sum(r["seconds"] for r in rounds),
        "labels": len(lat),
        "p50_ms": q(0.50),
        "p99_ms": q(0.99),
        "max_ms": 1e3 * lat[-1] if lat else float("nan"),
        "errors": sum(len(r["errors"]) for r in rounds),
        "error_kinds": sorted({e for r in rounds for e in r["errors"]}),
        "ran_out": any(r["ran_out"] for r in rounds),
        "held": min((r["held_min"] for r in rounds if "held_min" in r), default=0),
        "held_mean": statistics.fmean([r["held_mean"] for r in rounds]) if "held_mean" in rounds[0] else 0,
        "reopened": sum(r.get("reopened", 0) for r in rounds),
        "server_fds": max(r["server_fds"] for r in rounds),
        "server_rss_mib": max(r["server_rss_mib"] for r in rounds),
        "log_bytes": rounds[-1]["log_bytes"],
    }


ROWS = (  # the table's rows: label, key of the phase's summary, format
    ("labels/s", "labels_per_s", "{:.1f}"),
    ("label POST p50 (ms)", "p50_ms", "{:.1f}"),
    ("label POST p99 (ms)", "p99_ms", "{:.1f}"),
    ("label POST max (ms)", "max_ms", "{:.1f}"),
    ("labels answered", "labels", "{}"),
    ("failed requests", "errors", "{}"),
    ("idle connections held (min)", "held", "{}"),
    ("idle connections reopened", "reopened", "{}"),
    ("server open fds (max)", "server_fds", "{}"),
    ("server RSS (MiB)", "server_rss_mib", "{:.0f}"),
    ("server log (bytes, cumulative)", "log_bytes", "{}"),
)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--labellers", type=int, default=4)
    p.add_argument("--idle", type=int, default=1000)
    p.add_argument("--idle-mode", choices=["mixed", *IDLE_PAYLOADS], default="mixed")
    p.add_argument("--seconds", type=float, default=5.0, help="length of each phase")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--pause", type=float, default=0.0, help="seconds each labeller waits after an answer")
    p.add_argument("--tmpfs", action="store_true", help="run directory on /dev/shm (no disk fsync)")
    p.add_argument("--plain-uvicorn", action="store_true", help="serve with uvicorn's defaults (as before)")
    p.add_argument("--server-fd-limit", type=int, default=None, help="the server's file-descriptor soft limit")
    p.add_argument("--max-connections", type=int, default=None)
    p.add_argument("--request-timeout", type=float, default=10.0)
    return p.parse_args(argv)


def print_table(res: dict, idle: int) -> None:
    """The two phases side by side, then what failed and whether a labeller ran out of queries."""
    a, b = res["no idle"], res["with idle"]
    print(f"{'':32}{'no idle':>14}{f'{idle} idle':>14}")
    for label, key, fmt in ROWS:
        print(f"{label:32}{fmt.format(a[key]):>14}{fmt.format(b[key]):>14}")
    for name, r in res.items():
        if r["error_kinds"]:
            print(f"{name}: failures {r['error_kinds']}")
        if r["ran_out"]:
            print(f"{name}: a labeller ran out of queries before the phase ended (the rate is a lower bound)")


def main(argv=None) -> None:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] in ("--serve", "--hold"):
        role, *rest = sys.argv[1:]
        if role == "--serve":
            run_dir, port_file, plain, fd_limit, cap, timeout = rest
            return serve(run_dir, port_file, plain == "1", int(fd_limit) or None, int(cap) or None, float(timeout))
        port, count, mode = rest
        return hold(int(port), int(count), mode)
    args = parse_args(argv)
    from benchmarks._common import machine_line

    print(machine_line())
    print(
        f"server: {'uvicorn defaults' if args.plain_uvicorn else 'server_config'}"
        f"{f', fd soft limit {args.server_fd_limit}' if args.server_fd_limit else ''}"
        f"{f', max_connections {args.max_connections}' if args.max_connections else ''}; run directory on "
        f"{'/dev/shm' if args.tmpfs else tempfile.gettempdir()}; {args.labellers} labellers; "
        f"{args.idle} idle connections ({args.idle_mode}); {args.rounds} x {args.seconds:g} s per phase"
        f"{f'; {args.pause:g} s pause after each answer' if args.pause else ''}"
    )
    with tempfile.TemporaryDirectory(dir="/dev/shm" if args.tmpfs else None) as tmp:
        res = run_benchmark(
            tmp,
            labellers=args.labellers,
            idle=args.idle,
            seconds=args.seconds,
            rounds=args.rounds,
            idle_mode=args.idle_mode,
            pause=args.pause,
            plain=args.plain_uvicorn,
            server_fd_limit=args.server_fd_limit,
            max_connections=args.max_connections,
            request_timeout=args.request_timeout,
        )
    print_table(res, args.idle)


if __name__ == "__main__":
    main()
