"""End to end in real headless Chromium: mark steps in both clips, choose, find the quintuple stored.

Needs Debian's ``chromium`` and Python ``playwright`` (scripts/install_browser_test_deps.sh);
skips with the reason when either is missing. Uses a fake renderer: real MuJoCo
rendering is tested in test_human_api.py.
"""

import contextlib
import os
import shutil
import tempfile
import threading
import time

import numpy as np
import pytest
import torch

from human_server import live_server
from torchrl_annopref.human.testing import CHROMIUM, CHROMIUM_ARGS, random_pending_queries

T = 12


def _need_browser():
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError as err:
        pytest.skip(f"Python playwright is not installed ({err}); run scripts/install_browser_test_deps.sh")
    if not (os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        pytest.skip(f"no chromium at {CHROMIUM}; run scripts/install_browser_test_deps.sh")
    pytest.importorskip("uvicorn")
    pytest.importorskip("fastapi")


def stripes(render_info, segment):
    """96x96 frames: a bar that moves with the step, blue for one clip and green for the other."""
    side = int(segment["observation"][0, 0] > 0)
    for t in range(segment["observation"].shape[0]):
        f = np.full((96, 96, 3), 235, np.uint8)
        x = int(8 + 80 * t / max(1, T - 1))
        f[20:76, x - 4 : x + 4] = (40, 90, 200) if side == 0 else (40, 160, 80)
        yield f


def _pending():
    pending = random_pending_queries(2, steps=T)
    pending["segment_0", "observation"][..., 0, 0] = -1.0
    pending["segment_1", "observation"][..., 0, 0] = 1.0
    return pending


@pytest.fixture
def server(tmp_path):
    _need_browser()
    from torchrl_annopref.human import QueryQueue, create_app

    queue = QueryQueue(tmp_path / "run", env_name="fake")
    pending = _pending()
    qids = queue.publish(pending)
    with live_server(create_app(queue, renderer=stripes, token="tok123", prerender=2)) as (port, _):
        yield f"http://127.0.0.1:{port}/?token=tok123", queue, qids, pending


@contextlib.contextmanager
def _chromium():
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="annopref-chromium-")
    try:
        with sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(
                profile,
                executable_path=CHROMIUM,
                args=CHROMIUM_ARGS,
                headless=True,
                viewport={"width": 1000, "height": 820},
            )
            yield ctx
            ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


def test_label_a_pair_in_chromium(server):
    from playwright.sync_api import expect

    url, queue, qids, pending = server
    with _chromium() as ctx:
        page = ctx.new_page()
        page.set_default_timeout(10_000)
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        # the page runs under its Content-Security-Policy: Chromium reports any violation here
        page.on("console", lambda m: errors.append(m.text) if "Content Security Policy" in m.text else None)
        response = page.goto(url)
        assert "frame-ancestors 'none'" in response.headers["content-security-policy"]
        expect(page.locator("#progress")).to_contain_text("Query 1 of 2")
        expect(page.locator("#timeline-0 .cell")).to_have_count(T)
        expect(page.locator("#timeline-1 .cell:not(.missing)")).to_have_count(T)  # all frames loaded
        # playback moves the frame
        page.click("#play")
        page.wait_for_function("() => window.annopref.t >= 3")
        page.click("#play")
        # a click marks one step in the left clip ...
        page.click("#timeline-0 .cell[data-t='2']")
        # ... a drag marks steps 5..8 in the right clip
        box = lambda t: page.locator(f"#timeline-1 .cell[data-t='{t}']").bounding_box()  # noqa: E731
        b5, b8 = box(5), box(8)
        page.mouse.move(b5["x"] + b5["width"] / 2, b5["y"] + b5["height"] / 2)
        page.mouse.down()
        page.mouse.move(b8["x"] + b8["width"] / 2, b8["y"] + b8["height"] / 2, steps=6)
        page.mouse.up()
        expect(page.locator("#marks-1")).to_have_text("marked: 5–8")
        expect(page.locator("#marks-0")).to_have_text("marked: 2")
        assert page.locator("#img-1").evaluate("i => i.naturalWidth") == 96
        page.click("#btn-right")
        expect(page.locator("#message")).to_contain_text("saved: right, 5 steps marked")
        expect(page.locator("#progress")).to_contain_text("Query 2 of 2")

        # the second pair by keyboard: mark the current step of the left clip, choose left, then undo it
        page.keyboard.press("1")
        page.keyboard.press("ArrowLeft")
        expect(page.locator("#message")).to_contain_text("saved: left, 1 step marked")
        page.keyboard.press("u")
        expect(page.locator("#message")).to_contain_text("undone: left")
        expect(page.locator("#marks-0")).to_have_text("marked: 0")  # restored on screen
        page.keyboard.press("s")
        expect(page.locator("#message")).to_contain_text("saved: skip")
        expect(page.locator("#empty")).to_be_visible()
        assert not errors, errors

    label = queue.label(qids[0])
    assert label.choice == "right" and label.labeller.startswith("tab-")
    got = queue.consume()
    assert got.shape == (1,)  # the skipped second query is not a label
    expected = [t == 2 for t in range(T)], [5 <= t <= 8 for t in range(T)]
    assert got["preference"].tolist() == [1.0]
    assert got["annotated"].tolist() == [True]
    assert got["segment_0", "explanation"][0].tolist() == expected[0]
    assert got["segment_1", "explanation"][0].tolist() == expected[1]
    for seg in ("segment_0", "segment_1"):
        torch.testing.assert_close(got[seg, "observation"][0], pending[seg, "observation"][0])
        torch.testing.assert_close(got[seg, "action"][0], pending[seg, "action"][0])
    assert queue.label(qids[1]).choice == "skip"


ATTACK_PAGE = """<!doctype html><html><body>
<iframe name="a"></iframe><iframe name="b"></iframe><iframe name="c"></iframe>
<form id="undo" method="POST" target="a" action="APP/api/undo"><input name="x" value="1"></form>
<form id="label" method="POST" target="b" enctype="text/plain" action="APP/api/queries/QID/label">
  <input name='{"preference": "left", "x": "' value='"}'></form>
<form id="undo-multipart" method="POST" target="c" enctype="multipart/form-data" action="APP/api/undo">
  <input name="x" value="1"></form>
<script>
  for (const f of document.forms) f.submit();
  // JSON from another origin: the browser asks first (CORS preflight), the app never allows it
  fetch("APP/api/undo", {method: "POST", headers: {"Content-Type": "application/json"}, body: "{}"})
    .then(() => { document.title = "json sent"; }, () => { document.title = "json blocked"; });
</script></body></html>"""


@contextlib.contextmanager
def _attack_site(html: str):
    """Serves ``html`` from a plain HTTP server on another port of 127.0.0.1: another origin in the
    same (loopback) address space, so the browser's local-network checks do not stop its requests
    and what stops them has to be the app."""
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    class Page(BaseHTTPRequestHandler):
        def do_GET(self):
            body = html.encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Page)
    th = threading.Thread(target=httpd.serve_forever, daemon=True)
    th.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}"
    finally:
        httpd.shutdown()
        httpd.server_close()


def test_a_page_on_another_origin_cannot_label_or_undo_in_chromium(tmp_path):
    """The issue's attack in a real browser: a page on another origin auto-submits forms to the app,
    which has no token (loopback), and tries JSON with fetch. The app refuses the forms itself (403),
    the browser stops the JSON (the app grants no CORS preflight), and nothing changes."""
    _need_browser()
    from torchrl_annopref.human import QueryQueue, create_app

    queue = QueryQueue(tmp_path / "run", env_name="fake")
    qids = queue.publish(_pending())
    queue.add_label(qids[0], "right", labeller="anonymous")  # what a forged undo would withdraw
    with live_server(create_app(queue, renderer=stripes, prerender=0)) as (port, _):
        app_url = f"http://127.0.0.1:{port}"
        with _attack_site(ATTACK_PAGE.replace("APP", app_url).replace("QID", qids[1])) as evil, _chromium() as ctx:
            page = ctx.new_page()
            page.set_default_timeout(10_000)
            answers = []
            page.on(
                "response",
                lambda r: answers.append((r.request.method, r.url, r.status)) if r.url.startswith(app_url) else None,
            )
            page.goto(evil + "/attack.html")
            page.wait_for_function("() => document.title.startsWith('json')")
            deadline = time.time() + 10
            while len([a for a in answers if a[0] == "POST"]) < 3 and time.time() < deadline:
                page.wait_for_timeout(100)
            title = page.title()
    posts = sorted((url[len(app_url) :], status) for method, url, status in answers if method == "POST")
    assert posts == sorted([("/api/undo", 403), ("/api/undo", 403), (f"/api/queries/{qids[1]}/label", 403)]), answers
    assert title == "json blocked"
    assert queue.label(qids[0]).choice == "right" and queue.label(qids[1]) is None


def test_proposed_marks_are_shown_corrected_and_counted_in_chromium(tmp_path):
    """The model proposes steps 3-4 (left) and 7 (right); the person removes 4, adds 9 on the right and answers:
    the stored marks are the corrected ones, the queue keeps the proposals, and the answer's cost is 2 toggles,
    2 kept, 1 removed, 1 added. Once the run finishes, the page says it needs no more labels."""
    _need_browser()
    from playwright.sync_api import expect

    from torchrl_annopref.human import QueryQueue, create_app

    queue = QueryQueue(tmp_path / "run", env_name="fake")
    pending = _pending()[:1]
    pending["segment_0", "proposal"] = torch.tensor([[t in (3, 4) for t in range(T)]])
    pending["segment_1", "proposal"] = torch.tensor([[t == 7 for t in range(T)]])
    qid = queue.publish(pending)[0]
    with live_server(create_app(queue, renderer=stripes, prerender=1)) as (port, _), _chromium() as ctx:
        page = ctx.new_page()
        page.set_default_timeout(10_000)
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"http://127.0.0.1:{port}/")
        expect(page.locator("#timeline-0 .cell.proposed")).to_have_count(2)
        expect(page.locator("#timeline-0 .cell.marked")).to_have_count(2)  # proposals start as marks
        expect(page.locator("#marks-1")).to_have_text("marked: 7 · 1 proposed by the model (dashed)")
        page.click("#timeline-0 .cell[data-t='4']")  # removes a proposal: still framed, no longer marked
        expect(page.locator("#timeline-0 .cell.proposed:not(.marked)")).to_have_count(1)
        page.click("#timeline-1 .cell[data-t='9']")  # adds a mark of the person's own
        expect(page.locator("#marks-1")).to_have_text("marked: 7, 9 · 1 proposed by the model (dashed)")
        page.click("#btn-left")
        expect(page.locator("#message")).to_contain_text("saved: left, 3 steps marked")
        queue.finish()
        page.reload()
        expect(page.locator("#empty-finished")).to_be_visible()
        expect(page.locator("#empty-waiting")).to_be_hidden()
        assert not errors, errors
    label = queue.label(qid)
    assert label.explanation_0 == [t == 3 for t in range(T)]
    assert label.explanation_1 == [t in (7, 9) for t in range(T)]
    assert queue.get(qid)["proposals"] == [[t in (3, 4) for t in range(T)], [t == 7 for t in range(T)]]
    cost = queue.label_costs()[0]
    assert {
        k: cost[k]
        for k in ("toggles", "proposals_shown", "proposed", "proposals_kept", "proposals_removed", "marks_added")
    } == dict(toggles=2, proposals_shown=True, proposed=3, proposals_kept=2, proposals_removed=1, marks_added=1)
    assert cost["seconds"] is not None and cost["seconds"] >= 0
