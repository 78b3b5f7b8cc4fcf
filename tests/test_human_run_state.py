"""What the labelling app knows of the run: rounds published once, the store's room, a finished run;
and the protocol details a client relies on (strict JSON, HEAD, the request-head bound, retries)."""

from __future__ import annotations

import json
import socket
import sqlite3

import pytest
import torch

pytest.importorskip("fastapi")
pytest.importorskip("httpx")
from fastapi.testclient import TestClient

from human_server import live_server
from test_human_api import T, mask
from torchrl_annopref import PreferenceBuffer
from torchrl_annopref.human import FrameCache, HumanTeacher, QueryQueue, create_app
from torchrl_annopref.human.queue import QueryClosed, QueryConflict
from torchrl_annopref.human.testing import FakeRenderer, random_pending_queries


@pytest.fixture
def queue(tmp_path):
    return QueryQueue(tmp_path / "run", env_name="walker-walk")


def client_of(queue, **kwargs):
    app = create_app(queue, renderer=FakeRenderer(), prerender=0, start_renderer=False, **kwargs)
    return TestClient(app, headers={"X-Labeller": "tab-a"})


# -- rounds, room, finish -------------------------------------------------------------------------
def test_a_round_is_published_once_and_taken_up_again_by_its_number(queue):
    first = queue.publish(random_pending_queries(3, seed=0), round_index=0)
    again = queue.publish(random_pending_queries(3, seed=1), round_index=0)  # a resumed trainer's new draw of round 0
    assert again == first == queue.round_ids(0) and queue.counts()["total"] == 3
    second = queue.publish(random_pending_queries(3, seed=2), round_index=1)
    assert set(second).isdisjoint(first) and queue.counts()["total"] == 6
    with pytest.raises(ValueError, match="round 1 was published with 3 queries, now with 2"):
        queue.publish(random_pending_queries(2), round_index=1)
    with pytest.raises(ValueError, match="round_index must be an int >= 0"):
        queue.publish(random_pending_queries(2), round_index=-1)
    assert queue.publish(random_pending_queries(2)) != queue.publish(
        random_pending_queries(2)
    )  # no round: always new queries


def test_the_teacher_takes_up_the_answers_given_to_a_round_before_it_resumed(tmp_path):
    run_dir = tmp_path / "run"
    buffer = PreferenceBuffer(10, path=run_dir / "preferences")
    dead = HumanTeacher(run_dir, buffer=buffer, wait=False)
    qids = dead.publish(random_pending_queries(3, physics=False), round_index=0)  # then the trainer dies
    dead.queue.add_label(qids[0], "left", mask(1), mask())
    dead.queue.add_label(qids[2], "right")
    resumed = HumanTeacher(run_dir, buffer=PreferenceBuffer(10, path=run_dir / "preferences"), wait=False)
    labelled = resumed.label_round(random_pending_queries(3, seed=9, physics=False), 0)
    assert len(labelled) == 2 and resumed.queue.counts()["total"] == 3
    assert resumed.buffer.query_ids == [qids[0], qids[2]]
    assert labelled["preference"].tolist() == [0.0, 1.0] and labelled["segment_0", "explanation"][0].tolist() == mask(1)
    stored_obs = resumed.buffer[:]["segment_0", "observation"]
    assert torch.equal(
        stored_obs[0], random_pending_queries(3, physics=False)["segment_0", "observation"][0]
    )  # the dead run's


def test_consume_takes_no_more_than_the_store_has_room_for_and_keeps_the_rest(tmp_path, queue):
    qids = queue.publish(random_pending_queries(5, physics=False))
    for qid in qids:
        queue.add_label(qid, "equal")
    buffer = PreferenceBuffer(3, path=tmp_path / "labels")
    assert len(queue.consume(buffer=buffer)) == 3 and len(buffer) == 3
    assert queue.status_of(qids) == dict(zip(qids, ["consumed"] * 3 + ["labelled"] * 2))
    assert queue.run_state()["room"] == 0 and len(queue.consume(buffer=buffer)) == 0  # nothing dropped, nothing over


def test_add_label_refuses_what_the_store_has_no_room_for_before_storing_it(queue):
    qids = queue.publish(random_pending_queries(4, physics=False))
    queue.set_room(2)
    queue.add_label(qids[0], "left")
    queue.add_label(qids[1], "skip")  # a skip is never stored: it takes no room
    queue.add_label(qids[2], "right")
    with pytest.raises(QueryClosed, match="can store no more labels: 2 answers already wait"):
        queue.add_label(qids[3], "equal")
    assert queue.label(qids[3]) is None and queue.status_of([qids[3]]) == {qids[3]: "pending"}
    queue.add_label(qids[3], "skip")  # still allowed: the person can pass on it
    queue.set_room(None)
    assert queue.run_state() == {"finished": False, "room": None}


def test_finish_stores_what_was_answered_and_withdraws_the_rest_and_the_app_says_so(tmp_path, queue):
    qids = queue.publish(random_pending_queries(3, physics=False))
    queue.add_label(qids[0], "left")
    buffer = PreferenceBuffer(5, path=tmp_path / "labels")
    assert len(queue.finish(buffer=buffer)) == 1 and buffer.query_ids == [qids[0]]
    assert queue.counts() == dict(total=3, pending=0, labelled=1, skipped=0, consumed=1, withdrawn=2)
    assert queue.status_of(qids[1:]) == {q: "withdrawn" for q in qids[1:]}
    assert queue.pending_ids() == [] and queue.next_pending() is None
    with client_of(queue) as c:
        nxt = c.get("/api/next").json()
        assert nxt["query"] is None and nxt["status"]["finished"] is True
        r = c.post(f"/api/queries/{qids[1]}/label", json={"preference": "right"})
        assert r.status_code == 410 and "withdrawn: the run needs no more labels" in r.json()["error"]["message"]
        assert queue.label(qids[1]) is None
    again = queue.publish(random_pending_queries(1, physics=False))  # a run continued: new queries are offered again
    assert queue.run_state()["finished"] is False and queue.next_pending() == again[0]


def test_an_old_database_is_migrated_with_nothing_lost(tmp_path):
    """A queue written before rounds and withdrawals: its queries, labels and undo log survive, and it works on."""
    run_dir = tmp_path / "run"
    (run_dir / "human").mkdir(parents=True)
    old = QueryQueue(tmp_path / "template")
    qids = old.publish(random_pending_queries(2, physics=False))
    old.add_label(qids[0], "right", mask(2), mask())
    with sqlite3.connect(old.path) as src, sqlite3.connect(run_dir / "human" / "queue.sqlite") as dst:
        dst.executescript("""
            CREATE TABLE queries (seq INTEGER PRIMARY KEY AUTOINCREMENT, qid TEXT NOT NULL UNIQUE, created REAL NOT NULL,
                                  length INTEGER NOT NULL, render TEXT NOT NULL, data BLOB NOT NULL);
            CREATE TABLE labels (qid TEXT PRIMARY KEY REFERENCES queries(qid), choice TEXT NOT NULL, preference REAL,
                                 explanation_0 TEXT NOT NULL, explanation_1 TEXT NOT NULL, annotated INTEGER NOT NULL,
                                 labeller TEXT NOT NULL, created REAL NOT NULL, consumed REAL);
            CREATE TABLE undone (qid TEXT NOT NULL, choice TEXT NOT NULL, explanation_0 TEXT NOT NULL,
                                 explanation_1 TEXT NOT NULL, labeller TEXT NOT NULL, created REAL NOT NULL,
                                 undone REAL NOT NULL);""")
        dst.executemany(
            "INSERT INTO queries VALUES (?, ?, ?, ?, ?, ?)",
            src.execute("SELECT seq, qid, created, length, render, data FROM queries").fetchall(),
        )
        dst.executemany(
            "INSERT INTO labels VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            src.execute(
                "SELECT qid, choice, preference, explanation_0, explanation_1, annotated, labeller, created, consumed "
                "FROM labels"
            ),
        )
    migrated = QueryQueue(run_dir)
    with sqlite3.connect(migrated.path) as conn:
        assert {"round", "withdrawn", "proposal_0"} <= {row[1] for row in conn.execute("PRAGMA table_info(queries)")}
        assert {"shown", "toggles", "marks_added"} <= {row[1] for row in conn.execute("PRAGMA table_info(labels)")}
    cost = migrated.label_costs()
    assert len(cost) == 1 and cost[0]["marks"] == 1 and cost[0]["toggles"] is None and cost[0]["seconds"] is None
    assert migrated.counts() == dict(total=2, pending=1, labelled=1, skipped=0, consumed=0, withdrawn=0)
    assert migrated.label(qids[0]).explanation_0 == mask(2) and migrated.next_pending() == qids[1]
    consumed = migrated.consume()
    assert len(consumed) == 1 and consumed["preference"].tolist() == [1.0]
    QueryQueue(run_dir)  # opening it again changes nothing
    assert migrated.counts()["consumed"] == 1


# -- retries, strict JSON, HEAD ---------------------------------------------------------------------
def test_a_retried_answer_already_stored_is_saved_and_another_answer_is_a_conflict(queue):
    qid = queue.publish(random_pending_queries(1, physics=False))[0]
    body = {"preference": "left", "explanation_0": mask(0, 3), "explanation_1": mask()}
    with client_of(queue) as c:
        assert c.post(f"/api/queries/{qid}/label", json=body).status_code == 201
        retry = c.post(f"/api/queries/{qid}/label", json=body)
        assert retry.status_code == 200 and retry.json()["label"]["explanation_0"] == mask(0, 3)
        assert c.post(f"/api/queries/{qid}/label", json={**body, "preference": "right"}).status_code == 409
        other_tab = c.post(f"/api/queries/{qid}/label", json=body, headers={"X-Labeller": "tab-b"})
        assert other_tab.status_code == 409  # someone else's answer, even an equal one, is not this tab's retry
    with pytest.raises(QueryConflict, match="already answered"):
        queue.add_label(qid, "left", mask(0), mask())
    assert queue.add_label(qid, "left", mask(0, 3), None, labeller="tab-a").repeated


@pytest.mark.parametrize(
    "body, reason",
    [
        (b'{"preference": NaN}', "NaN is not a JSON number"),
        (b'{"preference": Infinity}', "Infinity is not a JSON number"),
        (b'{"preference": 1e999}', "1e999 is out of range"),
        (b'\xff\xfe{"preference": "left"}', "not UTF-8"),
        (b'{"preference": "left", "preference": "right"}', "['preference'] appear more than once"),
        (b'{"preference": "left"} trailing', "Extra data"),
    ],
)
def test_a_body_that_is_not_strict_json_gets_422_and_nothing_is_stored(queue, body, reason):
    qid = queue.publish(random_pending_queries(1, physics=False))[0]
    with client_of(queue) as c:
        r = c.post(f"/api/queries/{qid}/label", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and reason in r.json()["error"]["message"], r.text
    assert queue.label(qid) is None


def test_head_is_answered_on_every_get_endpoint_like_get_without_a_body(queue):
    qid = queue.publish(random_pending_queries(1))[0]
    with client_of(queue) as c:
        c.get(f"/api/queries/{qid}/frames/0/0.jpg")  # rendered, so that the frame exists
        for path in (
            "/",
            "/static/app.js",
            "/api/status",
            "/api/next",
            f"/api/queries/{qid}",
            f"/api/queries/{qid}/frames/0/0.jpg",
        ):
            get, head = c.get(path), c.head(path)
            assert head.status_code == get.status_code == 200, path
            assert head.content == b"" and head.headers["content-type"] == get.headers["content-type"], path
        assert c.head("/api/queries/" + "0" * 32).status_code == 404


def test_frames_ready_counts_the_frames_an_earlier_app_left_on_disk(queue):
    qid = queue.publish(random_pending_queries(1))[0]
    first = FrameCache(queue, FakeRenderer(), prerender=0)
    first._render(qid)
    for t in range(3, T):  # as if that app died after step 3 of both clips
        for s in (0, 1):
            first._frame(qid, s, t).unlink()
    (first._dir(qid) / "done.json").unlink()
    first._frame(qid, 1, 2).unlink()  # step 2 has only its first clip's frame
    assert FrameCache(queue, FakeRenderer(), prerender=0).ready(qid, T) == 2
    with client_of(queue) as c:
        assert c.get(f"/api/queries/{qid}").json()["frames_ready"] == 2


# -- the request head, over a real socket ---------------------------------------------------------
def _raw_request(port: int, head: bytes) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(head)  # one write
        reply = b""
        while chunk := sock.recv(65536):
            reply += chunk
            if b"\r\n\r\n" in reply and b"connection: close" not in reply.lower():
                break
        return reply


@pytest.mark.parametrize("size, refused", [(8 * 1024, False), (20 * 1024, True), (100 * 1024, True)])
def test_a_request_head_over_16_kib_gets_400_even_in_one_write(queue, size, refused):
    queue.publish(random_pending_queries(1))
    app = create_app(queue, renderer=FakeRenderer(), prerender=0, start_renderer=False)
    filler = b"X-Filler: " + b"a" * size + b"\r\n"
    head = b"GET /api/status HTTP/1.1\r\nHost: 127.0.0.1\r\n" + filler + b"Connection: close\r\n\r\n"
    with live_server(app) as (port, _):
        reply = _raw_request(port, head)
    status = int(reply.split(b" ", 2)[1])
    if refused:
        assert status == 400
        body = json.loads(reply.split(b"\r\n\r\n", 1)[1])
        assert body == {"error": {"status": 400, "message": "request head over 16384 bytes."}}
    else:
        assert status == 200


# -- proposed marks and the cost of an answer ---------------------------------------------------------
def with_proposals(n, steps_0, steps_1, seed=0):
    queries = random_pending_queries(n, seed=seed)
    queries["segment_0", "proposal"] = torch.tensor([mask(*steps_0)] * n)
    queries["segment_1", "proposal"] = torch.tensor([mask(*steps_1)] * n)
    return queries


def test_proposals_are_published_shown_and_kept_beside_the_final_marks(queue):
    import time

    qid = queue.publish(with_proposals(1, [1, 2], [4]))[0]
    plain = queue.publish(random_pending_queries(1, seed=1))[0]
    with client_of(queue) as c:
        before = time.time()
        shown = c.get("/api/next").json()["query"]
        assert shown["id"] == qid and shown["proposals"] == [mask(1, 2), mask(4)]
        body = {
            "preference": "left",
            "explanation_0": mask(1, 3),
            "explanation_1": mask(4),
            "toggles": 2,
            "proposals_shown": True,
        }
        assert c.post(f"/api/queries/{qid}/label", json=body).status_code == 201
        assert c.get("/api/next").json()["query"]["proposals"] is None
        assert (
            c.post(
                f"/api/queries/{plain}/label", json={"preference": "right", "explanation_0": mask(0), "toggles": 1}
            ).status_code
            == 201
        )
        after = time.time()
    first, second = queue.label_costs()
    assert (first["qid"], first["labeller"], first["choice"]) == (qid, "tab-a", "left")
    assert before <= first["shown"] <= first["answered"] <= after
    assert first["seconds"] == pytest.approx(first["answered"] - first["shown"])
    # proposed {0:1, 0:2, 1:4}, final {0:1, 0:3, 1:4}: kept 2, removed 1 (step 2), added 1 (step 3)
    assert {
        k: first[k]
        for k in (
            "marks",
            "toggles",
            "proposals_shown",
            "proposed",
            "proposals_kept",
            "proposals_removed",
            "marks_added",
        )
    } == dict(
        marks=3, toggles=2, proposals_shown=True, proposed=3, proposals_kept=2, proposals_removed=1, marks_added=1
    )
    assert {
        k: second[k] for k in ("marks", "toggles", "proposals_shown", "proposed", "proposals_kept", "marks_added")
    } == dict(marks=1, toggles=1, proposals_shown=False, proposed=None, proposals_kept=0, marks_added=1)
    consumed = queue.consume()
    assert "proposal" not in consumed["segment_0"].keys()  # the label store gets the person's marks only
    assert consumed["segment_0", "explanation"][0].tolist() == mask(1, 3)


def test_proposals_hidden_by_the_page_count_every_mark_as_added(queue):
    qid = queue.publish(with_proposals(1, [1], [2]))[0]
    queue.add_label(qid, "right", mask(1), mask(), labeller="x", toggles=1, proposals_shown=False)
    cost = queue.label_costs()[0]
    assert (cost["proposals_shown"], cost["proposals_kept"], cost["marks_added"], cost["seconds"]) == (
        False,
        0,
        1,
        None,
    )


@pytest.mark.parametrize(
    "body, field",
    [
        ({"toggles": -1}, "toggles"),
        ({"toggles": "3"}, "toggles"),
        ({"toggles": 1.5}, "toggles"),
        ({"proposals_shown": 1}, "proposals_shown"),
    ],
)
def test_a_bad_cost_field_gets_422_and_nothing_is_stored(queue, body, field):
    qid = queue.publish(random_pending_queries(1))[0]
    with client_of(queue) as c:
        r = c.post(f"/api/queries/{qid}/label", json={"preference": "left", **body})
    assert r.status_code == 422 and field in r.json()["error"]["message"] and queue.label(qid) is None


def test_proposals_for_one_segment_or_of_the_wrong_shape_are_refused_by_name(queue):
    one = random_pending_queries(2)
    one["segment_0", "proposal"] = torch.zeros(2, T, dtype=torch.bool)
    with pytest.raises(KeyError, match="propose for both segments or neither"):
        queue.publish(one)
    bad = with_proposals(2, [1], [1])
    bad["segment_1", "proposal"] = torch.zeros(2, T)
    with pytest.raises(ValueError, match=r"\('segment_1', 'proposal'\) must be bool \[N, T\] = \[2, 6\]"):
        queue.publish(bad)
    with pytest.raises(ValueError, match="toggles must be an int >= 0"):
        queue.add_label(queue.publish(random_pending_queries(1))[0], "left", toggles=-2)
    assert queue.counts()["total"] == 1


def test_the_teacher_publishes_proposals_from_round_1_on_and_not_again_for_a_taken_up_round(tmp_path):
    calls = []

    def proposer(queries):
        calls.append(queries.shape[0])
        queries["segment_0", "proposal"] = torch.ones(queries.shape[0], T, dtype=torch.bool)
        queries["segment_1", "proposal"] = torch.zeros(queries.shape[0], T, dtype=torch.bool)
        return queries

    teacher = HumanTeacher(tmp_path / "run", wait=False, proposer=proposer)
    first = teacher.label_round(random_pending_queries(2, seed=0), 0)
    assert len(first) == 0 and calls == []  # round 0: nothing to propose yet
    assert all(teacher.queue.get(q)["proposals"] is None for q in teacher.queue.round_ids(0))
    teacher.label_round(random_pending_queries(3, seed=1), 1)
    assert calls == [3]
    assert all(teacher.queue.get(q)["proposals"] == [[True] * T, [False] * T] for q in teacher.queue.round_ids(1))
    teacher.label_round(random_pending_queries(3, seed=2), 1)  # round 1 taken up after a crash: not proposed again
    assert calls == [3] and teacher.queue.counts()["total"] == 5
