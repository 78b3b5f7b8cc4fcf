"""Makes docs/img/labelling_app.png: the labelling page on two real walker-walk segments.

    MUJOCO_GL=osmesa python docs/_scripts/labelling_app_screenshot.py

Needs the `human` extra, Debian's chromium and Python playwright (scripts/install_browser_test_deps.sh).
"""

import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import uvicorn
from playwright.sync_api import expect, sync_playwright

from torchrl_annopref.human import DMCRenderer, QueryQueue, create_app
from torchrl_annopref.human.demo import publish_demo
from torchrl_annopref.human.testing import CHROMIUM, CHROMIUM_ARGS

OUT = Path(__file__).resolve().parents[1] / "img" / "labelling_app.png"


def main():
    run = Path(tempfile.mkdtemp(prefix="annopref-shot-"))
    publish_demo(run, "walker-walk", n=3, steps=50, seed=3)
    app = create_app(QueryQueue(run), renderer=DMCRenderer(240, 240))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    threading.Thread(target=srv.run, daemon=True).start()
    while not srv.started:
        time.sleep(0.05)
    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            tempfile.mkdtemp(),
            executable_path=CHROMIUM,
            args=CHROMIUM_ARGS,
            headless=True,
            viewport={"width": 1000, "height": 760},
        )
        page = ctx.new_page()
        page.goto(f"http://127.0.0.1:{port}/")
        expect(page.locator("#timeline-1 .cell:not(.missing)")).to_have_count(50, timeout=60_000)

        def drag(seg, a, b):
            box = lambda t: page.locator(f"#timeline-{seg} .cell[data-t='{t}']").bounding_box()  # noqa: E731
            ba, bb = box(a), box(b)
            page.mouse.move(ba["x"] + 2, ba["y"] + 10)
            page.mouse.down()
            page.mouse.move(bb["x"] + 2, bb["y"] + 10, steps=5)
            page.mouse.up()

        drag(0, 31, 36)
        drag(1, 12, 17)
        page.click("#timeline-1 .cell[data-t='40']")
        page.evaluate("window.annopref.t = 15")
        page.keyboard.press(".")  # re-render at step 16
        page.wait_for_timeout(300)
        page.screenshot(path=str(OUT), full_page=True)
        ctx.close()
    srv.should_exit = True
    print(f"wrote {OUT}")


if __name__ == "__main__":
    sys.exit(main())
