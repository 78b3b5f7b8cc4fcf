"""The labelling app without a browser: queue, storage, every endpoint and its bad inputs."""

import itertools
import json
import os
import re
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("fastapi")
pytest.importorskip("httpx")
from fastapi.testclient import TestClient

from torchrl_annopref import PreferenceBuffer
from torchrl_annopref.human import FrameCache, HumanTeacher, QueryConflict, QueryQueue, create_app
from torchrl_annopref.human.testing import FakeRenderer, random_pending_queries

T = 6  # the steps of random_pending_queries' segments, its default


@pytest.fixture
def run_dir(tmp_path):
    return tmp_path / "run"


@pytest.fixture
def published(run_dir):
    queue = QueryQueue(run_dir, env_name="walker-walk")
    qids = queue.publish(random_pending_queries(3))
    return queue, qids


@pytest.fixture
def client(published):
    queue, _ = published
    renderer = FakeRenderer()
    app = create_app(queue, renderer=renderer, prerender=0)
    with TestClient(app, headers={"X-Labeller": "tab-a"}) as c:
        c.renderer = renderer
        yield c


def mask(*steps, T=T):
    return [t in steps for t in range(T)]


def error_of(r):
    body = r.json()
    assert set(body) == {"error"} and body["error"]["status"] == r.status_code and body["error"]["message"]
    return body["error"]["message"]


# -- queue and storage -----------------------------------------------------------------------
def test_random_pending_queries_seeded_publishable_and_checked(run_dir):
    a, b = random_pending_queries(2, steps=3, seed=4), random_pending_queries(2, steps=3, seed=4)
    assert all(torch.equal(a[k], b[k]) for k in a.keys(True, True))
    assert not torch.equal(
        a["segment_0", "observation"], random_pending_queries(2, steps=3, seed=5)["segment_0", "observation"]
    )
    assert (
        a["segment_0", "physics"].dtype == torch.float64
        and "physics" not in random_pending_queries(1, physics=False)["segment_0"]
    )
    qids = QueryQueue(run_dir).publish(a)  # the queue's own checks accept the layout
    assert len(qids) == 2
    for bad in ({"n": 0}, {"n": 2, "steps": 0}):
        with pytest.raises(ValueError, match="n >= 1 and steps >= 1"):
            random_pending_queries(**bad)


def test_publish_label_consume_roundtrip_into_preference_buffer(run_dir):
    queue = QueryQueue(run_dir, env_name="walker-walk")
    pending = random_pending_queries(4)
    qids = queue.publish(pending)
    assert len(set(qids)) == 4 and queue.counts() == dict(
        total=4, pending=4, labelled=0, skipped=0, consumed=0, withdrawn=0
    )
    queue.add_label(qids[0], "left", mask(1, 2), mask(), labeller="x")
    queue.add_label(qids[1], "right", labeller="x")
    queue.add_label(qids[2], 0.5, mask(), mask(), annotated=True, labeller="x")
    queue.add_label(qids[3], "skip", mask(0), mask(0), labeller="x")

    # a restart of the trainer: a fresh object on the same directory
    got = QueryQueue(run_dir).consume()
    assert got.batch_size == torch.Size([3])
    assert got["preference"].tolist() == [0.0, 1.0, 0.5]
    assert got["annotated"].tolist() == [True, False, True]
    assert got["segment_0", "explanation"][0].tolist() == mask(1, 2)
    assert not got["segment_1", "explanation"].any()
    for i in range(3):
        for seg in ("segment_0", "segment_1"):
            for key in ("observation", "action", "env_reward"):
                torch.testing.assert_close(got[seg, key][i], pending[seg, key][i])
    assert ("segment_0", "physics") not in got.keys(include_nested=True)
    buf = PreferenceBuffer(10)
    buf.extend(got)
    assert len(buf) == 3 and buf.num_annotated == 2
    # exactly once
    assert QueryQueue(run_dir).consume().batch_size == torch.Size([0])
    assert queue.counts() == dict(total=4, pending=0, labelled=3, skipped=1, consumed=3, withdrawn=0)
    assert queue.status_of(qids + ["0" * 32]) == {
        qids[0]: "consumed",
        qids[1]: "consumed",
        qids[2]: "consumed",
        qids[3]: "skipped",
        "0" * 32: "unknown",
    }


def test_consume_into_buffer_is_all_or_nothing(published, tmp_path):
    queue, qids = published
    queue.add_label(qids[0], "left", labeller="x")
    buf = PreferenceBuffer(5, path=tmp_path / "buf")
    buf.extend(make_bad_schema())  # fixes a different schema (T=3): the next extend fails
    with pytest.raises(ValueError, match="schema"):
        queue.consume(buffer=buf)
    assert queue.counts()["consumed"] == 0
    good = PreferenceBuffer(5, path=tmp_path / "good")
    assert queue.consume(buffer=good).shape == (1,)
    assert len(PreferenceBuffer.load(tmp_path / "good")) == 1 and queue.counts()["consumed"] == 1


def make_bad_schema():
    td = random_pending_queries(1, steps=3, physics=False)
    td["preference"] = torch.tensor([1.0])
    return td


def test_queue_refuses_malformed_answers_and_second_answer(published):
    queue, qids = published
    with pytest.raises(ValueError, match="preference"):
        queue.add_label(qids[0], "up")
    with pytest.raises(ValueError, match="preference"):
        queue.add_label(qids[0], 0.3)
    with pytest.raises(ValueError, match="T=6"):
        queue.add_label(qids[0], "left", [True] * 5)
    with pytest.raises(KeyError):
        queue.add_label("../../etc/passwd", "left")
    with pytest.raises(ValueError, match="contradicts"):
        queue.add_label(qids[0], "left", mask(1), None, annotated=False)
    queue.add_label(qids[0], "left")
    with pytest.raises(QueryConflict):
        queue.add_label(qids[0], "right")
    with pytest.raises(KeyError, match="unknown"):
        queue.publish(
            TensorDict(
                {
                    "segment_0": {
                        "observation": torch.zeros(1, 2, 3),
                        "action": torch.zeros(1, 2, 1),
                        "secret": torch.zeros(1),
                    },
                    "segment_1": {},
                },
                [1],
            )
        )


def test_undo_is_per_labeller_and_only_before_consumption(published):
    queue, qids = published
    queue.add_label(qids[0], "left", labeller="a")
    queue.add_label(qids[1], "right", labeller="b")
    assert queue.undo_last("a").qid == qids[0]
    assert queue.label(qids[0]) is None and queue.label(qids[1]) is not None
    with pytest.raises(LookupError):
        queue.undo_last("a")
    queue.consume()
    with pytest.raises(QueryConflict, match="consumed"):
        queue.undo_last("b")


# -- endpoints ------------------------------------------------------------------------------
def test_page_and_static_files(client):
    r = client.get("/")
    assert r.status_code == 200 and "timeline-0" in r.text and "static/app.js" in r.text
    assert client.get("/static/app.js").headers["content-type"].startswith("text/javascript")
    assert client.get("/static/app.css").status_code == 200
    assert client.get("/static/..%2Fqueue.py").status_code == 404
    assert client.get("/static/index.html").status_code == 404


def test_status_next_and_query(client, published):
    _, qids = published
    assert client.get("/api/status").json() == dict(
        total=3, pending=3, labelled=0, skipped=0, consumed=0, withdrawn=0, finished=False
    )
    nxt = client.get("/api/next").json()
    q = nxt["query"]
    assert q["id"] == qids[0] and q["index"] == 1 and q["length"] == T and q["label"] is None
    assert q["env_name"] == "walker-walk" and nxt["status"]["total"] == 3
    assert client.get(f"/api/next?after={qids[0]}").json()["query"]["id"] == qids[1]
    assert client.get(f"/api/queries/{qids[2]}").json()["index"] == 3


def test_next_pending_passes_by_and_wraps_round(tmp_path):
    """next_pending against the rule written out over the full pending list, for every label state
    of six queries and every ``after``."""
    queue = QueryQueue(tmp_path, env_name="walker-walk")
    qids = queue.publish(random_pending_queries(6))
    rng = np.random.default_rng(0)
    for _ in range(12):
        for qid in [q for q in qids if queue.label(q) is None and rng.random() < 0.3]:
            queue.add_label(qid, "left", labeller="a")
        pending = [q for q in qids if queue.label(q) is None]
        assert queue.pending_ids() == pending and queue.pending_ids(limit=2) == pending[:2]
        for after in itertools.chain([None, "f" * 32], qids):
            if after in pending:
                i = pending.index(after)
                expected = (pending[i + 1 :] + pending[: i + 1])[0]
            else:
                expected = pending[0] if pending else None
            assert queue.next_pending(after) == expected, (after, pending)
        if not pending:
            break
    assert queue.next_pending() is None and queue.pending_ids() == []


def test_frames_rendered_once_and_cached_on_disk(client, published, run_dir):
    _, qids = published
    r = client.get(f"/api/queries/{qids[0]}/frames/1/5.jpg")
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg" and r.content[:2] == b"\xff\xd8"
    frames = client.app.state.frames
    deadline = time.time() + 5
    while not frames.is_done(qids[0]) and time.time() < deadline:
        time.sleep(0.02)
    files = sorted(p.name for p in (run_dir / "human" / "frames" / qids[0]).iterdir())
    assert files == ["done.json"] + [f"s{s}_{t:04d}.jpg" for s in (0, 1) for t in range(T)]
    assert client.get(f"/api/queries/{qids[0]}").json()["frames_ready"] == T
    for t in range(T):
        assert client.get(f"/api/queries/{qids[0]}/frames/0/{t}.jpg").status_code == 200
    assert client.renderer.calls == 2  # once per segment, never again


@pytest.mark.parametrize(
    "path",
    [
        "/api/queries/{bad}",
        "/api/queries/{bad}/frames/0/0.jpg",
        "/api/queries/{unknown}",
        "/api/queries/{unknown}/frames/0/0.jpg",
        "/api/queries/{qid}/frames/2/0.jpg",
        "/api/queries/{qid}/frames/0/6.jpg",
        "/api/queries/{qid}/frames/0/-1.jpg",
        "/api/queries/..%2F..%2Fqueue.sqlite",
        "/api/queries/%2E%2E/frames/0/0.jpg",
    ],
)
def test_unknown_or_out_of_range_is_404(client, published, path):
    _, qids = published
    r = client.get(path.format(bad="ZZ" + qids[0][2:], unknown="0" * 32, qid=qids[0]))
    assert r.status_code == 404, r.text
    error_of(r)


def test_label_endpoint(client, published):
    _, qids = published
    body = {"preference": "right", "explanation_0": mask(1), "explanation_1": mask(2, 3)}
    r = client.post(f"/api/queries/{qids[0]}/label", json=body)
    assert r.status_code == 201, r.text
    lab = r.json()["label"]
    assert lab["preference"] == 1.0 and lab["annotated"] and lab["explanation_1"] == mask(2, 3)
    assert r.json()["status"]["labelled"] == 1
    # stored before the reply: a separate connection sees it
    assert QueryQueue(client.app.state.queue.run_dir).label(qids[0]).explanation_0 == mask(1)
    r = client.post(f"/api/queries/{qids[0]}/label", json={"preference": "left"})
    assert r.status_code == 409 and "already" in error_of(r)
    r = client.post(f"/api/queries/{qids[1]}/label", json={"preference": 0.5})
    assert r.status_code == 201 and r.json()["label"]["annotated"] is False
    r = client.post(f"/api/queries/{qids[2]}/label", json={"preference": "skip", "explanation_0": mask(1)})
    assert r.status_code == 201 and r.json()["label"]["preference"] is None
    got = client.app.state.queue.consume()
    assert got["preference"].tolist() == [1.0, 0.5]
    assert client.get("/api/next").json()["query"] is None


@pytest.mark.parametrize(
    "body,status,words",
    [
        ({"preference": "up"}, 400, "preference"),
        ({"preference": 0.3}, 400, "preference"),
        ({"preference": 2}, 400, "preference"),
        ({"preference": "LEFT"}, 400, "preference"),
        (
            {"preference": True},
            422,
            "preference: Value error, must be 'left', 'right', 'equal', 'skip', 0, 0.5 or 1, not the JSON boolean true",
        ),
        ({"preference": False}, 422, "not the JSON boolean false"),
        ({"preference": "left", "explanation_0": [True] * 5}, 422, "T=6"),
        ({"preference": "left", "explanation_1": [False] * 7}, 422, "T=6"),
        ({"preference": "left", "explanation_0": ["yes"] * 6}, 422, "explanation_0"),
        ({"preference": "left", "explanation_0": [1, 0, 0, 0, 0, 0]}, 422, "explanation_0"),
        ({"preference": "left", "annotated": False, "explanation_0": mask(1)}, 422, "contradicts"),
        ({"preference": "left", "path": "/etc/passwd"}, 422, "path"),
        ({}, 422, "preference"),
        ([1, 2], 422, "body"),
    ],
)
def test_label_bad_inputs(client, published, body, status, words):
    _, qids = published
    r = client.post(f"/api/queries/{qids[0]}/label", json=body)
    assert r.status_code == status, r.text
    assert words in error_of(r)
    assert client.app.state.queue.label(qids[0]) is None


def test_label_unknown_query_and_bad_json_and_body_limit(client, published):
    _, qids = published
    assert client.post(f"/api/queries/{'0' * 32}/label", json={"preference": "left"}).status_code == 404
    assert client.post("/api/queries/abc/label", json={"preference": "left"}).status_code == 404
    r = client.post(f"/api/queries/{qids[0]}/label", content=b"{not json", headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    r = client.post(
        f"/api/queries/{qids[0]}/label", content=b"x" * (64 * 1024 + 1), headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 413 and "bytes" in error_of(r)

    def chunks():  # no Content-Length: counted while streaming
        for _ in range(70):
            yield b" " * 1024

    r = client.post(f"/api/queries/{qids[0]}/label", content=chunks(), headers={"Content-Type": "application/json"})
    assert r.status_code == 413
    r = client.post(f"/api/queries/{qids[0]}/label", json={"preference": "left"}, headers={"X-Labeller": "../x"})
    assert r.status_code == 400
    assert client.app.state.queue.label(qids[0]) is None


def test_undo_endpoint(client, published):
    _, qids = published
    assert client.post("/api/undo", json={}).status_code == 404
    client.post(f"/api/queries/{qids[0]}/label", json={"preference": "left", "explanation_0": mask(0)})
    client.post(f"/api/queries/{qids[1]}/label", json={"preference": "right"}, headers={"X-Labeller": "tab-b"})
    r = client.post("/api/undo", json={})
    assert r.status_code == 200 and r.json()["undone"]["query_id"] == qids[0]
    assert r.json()["undone"]["explanation_0"] == mask(0) and r.json()["status"]["labelled"] == 1
    assert client.post("/api/undo", json={}).status_code == 404  # tab-a has nothing left
    client.app.state.queue.consume()
    r = client.post("/api/undo", json={}, headers={"X-Labeller": "tab-b"})
    assert r.status_code == 409 and "consumed" in error_of(r)
    assert client.get("/api/next").json()["query"]["id"] == qids[0]  # pending again


def test_two_tabs_at_once_label_a_query_once(published):
    queue, qids = published
    app = create_app(queue, renderer=FakeRenderer(), prerender=0)
    codes = []
    barrier = threading.Barrier(8)

    def submit(i):
        with TestClient(app, headers={"X-Labeller": f"tab-{i}"}) as c:
            barrier.wait()
            codes.append(c.post(f"/api/queries/{qids[0]}/label", json={"preference": "left"}).status_code)

    threads = [threading.Thread(target=submit, args=(i,)) for i in range(8)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    assert sorted(codes) == [201] + [409] * 7
    assert queue.consume().shape == (1,)


def test_token_and_host_checks(published):
    queue, qids = published
    app = create_app(queue, renderer=FakeRenderer(), token="s3cret", prerender=0)
    with TestClient(app) as c:
        assert c.get("/").status_code == 200 and c.get("/static/app.js").status_code == 200  # no data in them
        for path in ("/api/status", "/api/next", f"/api/queries/{qids[0]}", f"/api/queries/{qids[0]}/frames/0/0.jpg"):
            r = c.get(path)
            assert r.status_code == 401 and "token" in error_of(r)
        assert c.get("/api/status", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.get("/api/status", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert c.get("/api/status?token=s3cret").status_code == 200
        assert c.post("/api/undo", json={}).status_code == 401
        assert c.post(f"/api/queries/{qids[0]}/label", json={"preference": "left"}).status_code == 401
        assert c.post(f"/api/queries/{qids[0]}/label?token=s3cret", json={"preference": "left"}).status_code == 201
    local = create_app(queue, renderer=FakeRenderer(), prerender=0)
    with TestClient(local) as c:
        assert c.get("/api/status", headers={"Host": "evil.example"}).status_code == 400
        assert c.get("/api/status", headers={"Host": "127.0.0.1:8765"}).status_code == 200


def test_host_guard(published):
    """Only the named hosts (a port is ignored; '*.domain' matches its subdomains) reach the app;
    any other gets the app's JSON error naming the Host, before the token is even looked at."""
    queue, _ = published
    app = create_app(
        queue,
        renderer=FakeRenderer(),
        prerender=0,
        token="t0k",
        allowed_hosts=["localhost", "[::1]", "*.lab.example", "Labelling.Example"],
    )
    with TestClient(app) as c:
        for host, status in [
            ("localhost", 200),
            ("LOCALHOST:8765", 200),
            ("[::1]:8765", 200),
            ("[::1]", 200),
            ("a.lab.example", 200),
            ("b.a.lab.example:80", 200),
            ("labelling.example", 200),
            ("lab.example", 400),
            ("evil.example", 400),
            ("localhost.evil.example", 400),
            ("[::2]:8765", 400),
            ("[::1", 400),
            ("", 400),
            ("evil-lab.example", 400),
        ]:
            r = c.get("/api/status?token=t0k", headers={"Host": host})
            assert r.status_code == status, host
            if status == 400:
                assert f"Host {host!r} is not served here" in error_of(r) and "--allowed-host" in error_of(r)
        assert c.get("/api/status", headers={"Host": "evil.example"}).status_code == 400  # host before token
    with TestClient(create_app(queue, renderer=FakeRenderer(), prerender=0, allowed_hosts=["*"])) as c:
        assert c.get("/api/status", headers={"Host": "anything.example"}).status_code == 200
    for bad in ["lab*.example", "*lab.example", "", "a.*"]:
        with pytest.raises(ValueError, match=re.escape(f"allowed_hosts: {bad!r} is not a host name")):
            create_app(queue, renderer=FakeRenderer(), prerender=0, allowed_hosts=[bad])


def test_cli_refuses_public_bind_without_token(tmp_path):
    from torchrl_annopref.human.__main__ import main

    with pytest.raises(SystemExit):
        main([str(tmp_path), "--host", "0.0.0.0"])
    with pytest.raises(SystemExit):
        main([str(tmp_path / "missing")])


# -- background rendering and the teacher -------------------------------------------------------
def test_frame_cache_prerenders_pending_queries(published):
    queue, qids = published
    renderer = FakeRenderer()
    cache = FrameCache(queue, renderer, prerender=2, poll_interval=0.05).start()
    try:
        deadline = time.time() + 5
        while not (cache.is_done(qids[0]) and cache.is_done(qids[1])) and time.time() < deadline:
            time.sleep(0.02)
        assert cache.is_done(qids[0]) and cache.is_done(qids[1])
        time.sleep(0.2)
        assert not cache.is_done(qids[2]) and renderer.calls == 4  # only the next two
    finally:
        cache.stop()
    meta = json.loads((queue.dir / "frames" / qids[0] / "done.json").read_text())
    assert meta["length"] == T and meta["width"] == 16


def test_frame_cache_reports_renderer_errors(published):
    queue, qids = published

    def broken(info, seg):
        raise ValueError("no physics")
        yield  # pragma: no cover

    cache = FrameCache(queue, broken, prerender=0)
    try:
        with pytest.raises(RuntimeError, match="no physics"):
            cache.frame_path(qids[0], 0, 0, timeout=5)
    finally:
        cache.stop()


def test_human_teacher_no_wait_and_wait(run_dir):
    teacher = HumanTeacher(run_dir, env_name="walker-walk", wait=False)
    got = teacher(random_pending_queries(2))
    assert got.shape == (0,)
    queue = QueryQueue(run_dir)
    queue.add_label(teacher.last_query_ids[0], "right", mask(1), mask(), labeller="p")
    assert teacher().shape == (1,) and teacher().shape == (0,)

    waiting = HumanTeacher(run_dir, wait=True, timeout=10, poll_interval=0.02)

    def person():
        while len(waiting.last_query_ids) < 2:
            time.sleep(0.01)
        a, b = waiting.last_query_ids
        queue.add_label(a, "left", labeller="p")
        queue.add_label(b, "skip", labeller="p")

    th = threading.Thread(target=person)
    th.start()
    t0 = time.time()
    got = waiting(random_pending_queries(2, seed=1))
    th.join()
    assert time.time() - t0 < 5
    assert got["preference"].tolist() == [0.0]  # the skipped one is not returned
    # the old unlabelled query is still pending; a timeout returns what arrived
    short = HumanTeacher(run_dir, wait=True, timeout=0.1, poll_interval=0.02)
    t0 = time.time()
    assert short(random_pending_queries(1, seed=2)).shape == (0,) and time.time() - t0 < 2
    assert queue.counts()["pending"] == 2


# -- real MuJoCo ------------------------------------------------------------------------------
_DMC_SCRIPT = r"""
import os, sys
os.environ["MUJOCO_GL"] = "osmesa"; os.environ["PYOPENGL_PLATFORM"] = "osmesa"
try:
    from dm_control import suite
    env = suite.load("walker", "walk", task_kwargs={"random": 0})
    env.physics.render(8, 8, camera_id=0)
except Exception as err:
    print("SKIP", type(err).__name__, err); sys.exit(0)
import numpy as np, torch
from tensordict import TensorDict
from torchrl_annopref.human import DMCRenderer
# record the states through TorchRL, as a recipe would
from torchrl.envs import DMControlEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl_annopref.human import DMCPhysicsState
tenv = TransformedEnv(DMControlEnv("walker", "walk"), DMCPhysicsState())
check_env_specs(tenv)
roll = tenv.rollout(5)
assert roll["physics"].shape == (5, 18) and roll["physics"].dtype == torch.float64
assert torch.equal(roll["next", "physics"][:-1], roll["physics"][1:])
seg = TensorDict({"physics": roll["physics"]}, batch_size=[])
frames = list(DMCRenderer(64, 64)({"env_name": "walker-walk"}, seg))
assert len(frames) == 5 and all(f.shape == (64, 64, 3) and f.dtype == np.uint8 for f in frames)
assert frames[0].std() > 1 and any(np.abs(frames[0].astype(int) - f).sum() > 0 for f in frames[1:])
# the same state renders the same picture
first = TensorDict({"physics": seg["physics"][:1]}, batch_size=[])
again = list(DMCRenderer(64, 64)({"env_name": "walker/walk"}, first))
assert np.array_equal(again[0], frames[0])
print("OK")
os._exit(0)  # dm_control's GL cleanup at exit is noisy
"""


def test_dmc_renderer_real_mujoco():
    out = subprocess.run(
        [sys.executable, "-c", _DMC_SCRIPT], capture_output=True, text=True, timeout=120, env={**os.environ}
    )
    if out.stdout.startswith("SKIP"):
        pytest.skip(f"MuJoCo offscreen rendering with MUJOCO_GL=osmesa unavailable: {out.stdout.strip()}")
    assert out.returncode == 0 and out.stdout.strip().endswith("OK"), out.stdout + out.stderr
