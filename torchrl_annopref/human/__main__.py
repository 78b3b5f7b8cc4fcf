"""``python -m torchrl_annopref.human RUN_DIR [--host 127.0.0.1] [--port 8765] [--token T]``."""

from __future__ import annotations

import argparse
import ipaddress
import os
import secrets
import sys


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m torchrl_annopref.human", description=__doc__)
    p.add_argument("run_dir", help="the training run's directory (queries are in RUN_DIR/human/)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--token", default=os.environ.get("ANNOPREF_TOKEN"),
                   help="access token every request must carry (env ANNOPREF_TOKEN); "
                        "'auto' makes a random one. Required when --host is not a loopback address.")
    p.add_argument("--allow-no-token", action="store_true",
                   help="serve a non-loopback address without a token (not recommended)")
    p.add_argument("--width", type=int, default=240)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--camera", default="0", help="MuJoCo camera id or name (default 0)")
    p.add_argument("--full-quality", action="store_true", help="render shadows and reflections (about 5x slower)")
    p.add_argument("--prerender", type=int, default=4, help="pending queries rendered ahead")
    p.add_argument("--renderer", default="dmc", help="'dmc' or 'module:callable' returning a renderer")
    args = p.parse_args(argv)

    if not os.path.isdir(args.run_dir):
        p.error(f"{args.run_dir} is not a directory")
    if args.token == "auto":
        args.token = secrets.token_urlsafe(16)
    if not _is_loopback(args.host) and not args.token and not args.allow_no_token:
        p.error("binding a non-loopback address needs --token (or --allow-no-token)")
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    if os.environ["MUJOCO_GL"] == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

    import uvicorn

    from torchrl_annopref.human.app import create_app
    from torchrl_annopref.human.render import DMCRenderer

    if args.renderer == "dmc":
        camera = int(args.camera) if args.camera.lstrip("-").isdigit() else args.camera
        renderer = DMCRenderer(args.width, args.height, camera, fast=not args.full_quality)
    else:
        import importlib

        module, _, name = args.renderer.partition(":")
        renderer = getattr(importlib.import_module(module), name)()
    app = create_app(args.run_dir, renderer=renderer, token=args.token, prerender=args.prerender,
                     allowed_hosts=None if _is_loopback(args.host) else ["*"])
    shown = "localhost" if _is_loopback(args.host) else args.host
    url = f"http://{shown}:{args.port}/" + (f"?token={args.token}" if args.token else "")
    print(f"labelling {args.run_dir} at {url}", file=sys.stderr, flush=True)
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning")
    return 0


if __name__ == "__main__":
    sys.exit(main())
