"""``python -m torchrl_annopref.human RUN_DIR [--host 127.0.0.1] [--port 8765] [--token T]``."""

from __future__ import annotations

import argparse
import ipaddress
import os
import resource
import secrets
import socket
import sys

_WILDCARDS = ("0.0.0.0", "::", "")


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"must be an integer in 1-65535, or 0 for any free port (got {text!r})")
    return port


def _host_name(host: str) -> str:
    """``host`` as it appears in a Host header and a URL (IPv6 addresses in brackets)."""
    return f"[{host}]" if ":" in host else host


def _machine_names() -> list[str]:
    """This machine's host names and the addresses they resolve to: what a wildcard bind is reached by."""
    names = {socket.gethostname(), socket.getfqdn()}
    for name in list(names):
        try:
            names.update(str(info[4][0]) for info in socket.getaddrinfo(name, None, type=socket.SOCK_STREAM))
        except OSError:
            pass
    return sorted(_host_name(n) for n in names if n)


def _raise_fd_limit() -> int:
    """Raises the soft file-descriptor limit to the hard one (each open connection holds one)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != hard:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
            soft = hard
        except (ValueError, OSError):
            pass
    return soft


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m torchrl_annopref.human", description=__doc__)
    p.add_argument("run_dir", help="the training run's directory (queries are in RUN_DIR/human/)")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1: this machine only; 0.0.0.0 or :: for every address)",
    )
    p.add_argument("--port", type=_port, default=8765, help="1-65535, or 0 for any free port (default 8765)")
    p.add_argument(
        "--token",
        default=os.environ.get("ANNOPREF_TOKEN"),
        help="access token every request must carry (env ANNOPREF_TOKEN); "
        "'auto' makes a random one. Required when --host is not a loopback address.",
    )
    p.add_argument(
        "--allow-no-token", action="store_true", help="serve a non-loopback address without a token (not recommended)"
    )
    p.add_argument(
        "--allowed-host",
        action="append",
        default=[],
        metavar="NAME",
        help="also accept this Host name (repeatable; '*' accepts any, which turns the guard "
        "against DNS rebinding off). Default: localhost names, the bound address, and for "
        "0.0.0.0/:: this machine's names and addresses.",
    )
    p.add_argument(
        "--request-timeout",
        type=float,
        default=10.0,
        help="seconds a connection has to send a complete request (default 10)",
    )
    p.add_argument(
        "--max-connections",
        type=int,
        default=None,
        help="open connections at most (default 2048, fewer under a low file-descriptor limit)",
    )
    p.add_argument("--width", type=int, default=240)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--camera", default="0", help="MuJoCo camera id or name (default 0)")
    p.add_argument("--full-quality", action="store_true", help="render shadows and reflections (about 5x slower)")
    p.add_argument("--prerender", type=int, default=4, help="pending queries rendered ahead")
    p.add_argument("--renderer", default="dmc", help="'dmc' or 'module:callable' returning a renderer")
    return p


def _check(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuses (``p.error``) what cannot be served and warns of what is served unguarded; makes an 'auto' token."""
    if not os.path.isdir(args.run_dir):
        p.error(f"{args.run_dir} is not a directory")
    if args.token == "auto":
        args.token = secrets.token_urlsafe(16)
    if args.request_timeout <= 0:
        p.error(f"--request-timeout must be > 0 seconds (got {args.request_timeout})")
    if args.max_connections is not None and args.max_connections < 1:
        p.error(f"--max-connections must be >= 1 (got {args.max_connections})")
    if not _is_loopback(args.host) and not args.token:
        if not args.allow_no_token:
            p.error("binding a non-loopback address needs --token (or --allow-no-token)")
        print(
            f"WARNING: serving {args.host or 'every address'} without a token (--allow-no-token): anyone who "
            f"can reach it can see the queries and answer or undo labels.",
            file=sys.stderr,
            flush=True,
        )
    if "*" in args.allowed_host:
        print(
            "WARNING: --allowed-host '*': any Host header is accepted (no guard against DNS rebinding).",
            file=sys.stderr,
            flush=True,
        )


def _renderer(args: argparse.Namespace):
    """The renderer ``--renderer`` names: DMC's (with ``--width``, ``--height``, ``--camera``) or ``module:callable``'s."""
    from torchrl_annopref.human.render import DMCRenderer

    if args.renderer == "dmc":
        camera = int(args.camera) if args.camera.lstrip("-").isdigit() else args.camera
        renderer = DMCRenderer(args.width, args.height, camera, fast=not args.full_quality)
    else:
        import importlib

        module, _, name = args.renderer.partition(":")
        renderer = getattr(importlib.import_module(module), name)()
    return renderer


def _url(args: argparse.Namespace, port: int) -> str:
    """Where the app is reached, token included."""
    query = f"?token={args.token}" if args.token else ""
    if args.host in _WILDCARDS:
        return (
            f"http://{_host_name(socket.gethostname())}:{port}/{query} (listening on every address; "
            f"on this machine http://localhost:{port}/{query})"
        )
    return f"http://{'localhost' if _is_loopback(args.host) else _host_name(args.host)}:{port}/{query}"


def main(argv=None) -> int:
    p = _parser()
    args = p.parse_args(argv)
    _check(p, args)
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    if os.environ["MUJOCO_GL"] == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

    from torchrl_annopref.human.app import LOCAL_HOSTS, create_app, run_server, server_config

    renderer = _renderer(args)
    allowed = list(LOCAL_HOSTS)
    allowed += _machine_names() if args.host in _WILDCARDS else [_host_name(args.host)]
    allowed += args.allowed_host
    try:
        app = create_app(
            args.run_dir,
            renderer=renderer,
            token=args.token,
            prerender=args.prerender,
            allowed_hosts=sorted(set(allowed)),
        )
    except ValueError as err:  # a malformed --allowed-host
        p.error(str(err).replace("allowed_hosts:", "--allowed-host"))
    _raise_fd_limit()
    config = server_config(
        app, host=args.host, port=args.port, request_timeout=args.request_timeout, max_connections=args.max_connections
    )
    sock = config.bind_socket()  # bound here, so a --port 0 URL names the real port
    print(f"labelling {args.run_dir} at {_url(args, sock.getsockname()[1])}", file=sys.stderr, flush=True)
    run_server(config, sockets=[sock])
    return 0


if __name__ == "__main__":
    sys.exit(main())
