"""A human round across two processes, killed anywhere: every acknowledged label stored exactly once.

The trainer (a child forked by a forkserver, running :class:`PreferenceFeedback` with a :class:`HumanTeacher`, and
checkpointing as the recipe does: before a due round, after it, and after ``finish`` at the end)
and a person answering through the labelling app's HTTP API (in this process, as the page's app.js
does: ``GET /api/next``, ``POST /api/queries/{id}/label``) share one run directory. The trainer is
SIGKILLed at every file operation it makes (each SQLite commit, each write of the label store and
of the checkpoint), or by this process after the person's j-th acknowledged answer, the person
answers on while it is down, and it is restarted from its checkpoint until it finishes. The app is
killed before and after the commit of a label, and the person retries. Each time, once the run has
finished:

- every answer acknowledged to the person (201, or 200 for a retry of an answer already stored) is
  in the preference buffer exactly once, with the preference and marks the person gave;
- the buffer holds nothing else, and the queue published no more queries than the budget;
- the run finished (every round run, ``finish`` called) and the app offers nothing more: an answer to
  a withdrawn query is refused (410) with nothing stored.

The same for the teacher's ``wait=False``, ``timeout`` and ``min_labels`` options. ``-s`` prints
each sweep's figures (docs/human.md quotes them).
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import signal
import sqlite3
import time
import traceback
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("fastapi")
pytest.importorskip("httpx")
from fastapi.testclient import TestClient

from test_fault_injection import _kill_at
from torchrl_annopref import (
    AnnotatedPreferenceLoss,
    PreferenceBuffer,
    PreferenceFeedback,
    RewardModelEnsemble,
    TrajectoryBuffer,
)
from torchrl_annopref.human import HumanTeacher, QueryQueue, create_app
from torchrl_annopref.human.testing import FakeRenderer

pytestmark = pytest.mark.skipif(
    "forkserver" not in multiprocessing.get_all_start_methods(), reason="the trainers are forked by a forkserver"
)

BUDGET, PER_ROUND, EVERY, FRAMES, SEGMENT = 9, 3, 40, 160, 5
POLICIES = {  # the HumanTeacher options a run may use
    "wait": dict(wait=True),
    "no_wait": dict(wait=False),
    "timeout": dict(wait=True, timeout=0.02),
    "min_labels": dict(wait=True, min_labels=2),
}


# -- the trainer ---------------------------------------------------------------------------------
def episode_batch(start: int) -> TensorDict:
    g = torch.Generator().manual_seed(start)
    obs = torch.randn(EVERY, 3, generator=g)
    done = (torch.arange(start, start + EVERY) % 20 == 19).unsqueeze(-1)
    return TensorDict(
        {"observation": obs, "action": torch.rand(EVERY, 1, generator=g), "next": {"reward": obs[:, :1], "done": done}},
        [EVERY],
    )


def trainer(run_dir: Path, policy: str) -> None:
    """The recipe's loop in small: rounds when due, a checkpoint before and after each, ``finish`` at the end."""
    buffer = PreferenceBuffer(BUDGET, path=run_dir / "preferences")
    teacher = HumanTeacher(run_dir, buffer=buffer, poll_interval=0.002, **POLICIES[policy])
    loss = AnnotatedPreferenceLoss(
        RewardModelEnsemble(3, 1, num_members=2, num_cells=8, depth=1, seed=0),
        explanation="contribution",
        structural_coef=0.0,
    )
    feedback = PreferenceFeedback(
        TrajectoryBuffer(10, segment_length=SEGMENT, seed=0),
        loss,
        buffer,
        teacher,
        start_frames=EVERY,
        every=EVERY,
        max_queries=BUDGET,
        per_round=PER_ROUND,
        max_epochs=1,
        seed=0,
    )
    checkpoint = run_dir / "checkpoint.pt"
    state = {"frames": 0, "finished": False}
    if checkpoint.exists():
        saved = torch.load(checkpoint, weights_only=False)
        state = saved["state"]
        feedback.load_state_dict(saved["feedback"])

    def save():
        torch.save({"state": state, "feedback": feedback.state_dict()}, run_dir / "checkpoint.tmp")
        os.replace(run_dir / "checkpoint.tmp", checkpoint)

    while True:
        if feedback.round_due:  # also right after a resume from the checkpoint taken before a round
            save()  # a crash during the round resumes here
            feedback.run_round()
            save()
        if state["frames"] >= FRAMES:
            break
        feedback.extend(episode_batch(state["frames"]))
        state["frames"] += EVERY
        if policy == "no_wait":
            time.sleep(0.02)  # steps take time: the person answers meanwhile
    feedback.finish()
    state["finished"] = True
    save()


# The trainers are forked by a forkserver, a process of one thread: a child forked from this process could inherit a
# lock that one of its threads held at the fork (the app's worker thread under TestClient, inside SQLite), and once
# hung for ever on SQLite's allocator mutex before its first query.
FORKSERVER = multiprocessing.get_context("forkserver")
# The heavy imports done once, in the server, so that each trainer imports only the tests' own code (the server
# cannot preload this module: Python 3.11's forkserver imports its preload before it sets sys.path, where tests/ is).
FORKSERVER.set_forkserver_preload(
    ["torch", "tensordict", "torchrl_annopref", "torchrl_annopref.human", "fastapi.testclient", "pytest"]
)


def _trainer_process(run_dir: Path, policy: str, kill_at: int | None) -> None:
    status = 1
    try:
        multiprocessing.set_start_method("fork", force=True)  # as in test_fault_injection: no semaphores left
        torch.set_num_threads(1)
        if kill_at is not None:
            _kill_at(kill_at)
        trainer(run_dir, policy)
        status = 0
    except BaseException:  # noqa: BLE001 - the trainer reports any failure, then exits
        traceback.print_exc()
    finally:
        os._exit(status)  # no file operation of multiprocessing's own after the trainer's (the kill points)


def start_trainer(run_dir: Path, policy: str, kill_at: int | None = None) -> multiprocessing.Process:
    trainer_process = FORKSERVER.Process(target=_trainer_process, args=(run_dir, policy, kill_at))
    trainer_process.start()
    return trainer_process


def exited(trainer_process: multiprocessing.Process, block: bool = False) -> int | None:
    """None while the trainer runs; then -signal if killed, else its exit status."""
    trainer_process.join(None if block else 0)
    return trainer_process.exitcode


# -- the person ----------------------------------------------------------------------------------
class Person:
    """Answers what the app offers, as app.js does, and keeps every answer acknowledged to it."""

    def __init__(self, client: TestClient):
        self.client, self.acknowledged, self.refused = client, {}, 0

    @staticmethod
    def answer_for(qid: str, T: int) -> dict:
        """A fixed answer per query (some skips, some equal, marks on some steps)."""
        h = hashlib.sha256(qid.encode()).digest()
        choice = ("left", "right", "equal", "skip", "right")[h[0] % 5]
        if choice == "skip":
            return {"preference": "skip"}
        return {
            "preference": choice,
            "explanation_0": [bool(h[1 + t] % 3 == 0) for t in range(T)],
            "explanation_1": [bool(h[1 + T + t] % 4 == 0) for t in range(T)],
        }

    def post(self, qid: str, body: dict):
        r = self.client.post(f"/api/queries/{qid}/label", json=body)
        if r.status_code in (200, 201):
            self.acknowledged[qid] = body
        elif r.status_code == 410:
            self.refused += 1
        else:
            raise AssertionError(f"unexpected answer {r.status_code}: {r.text}")
        return r

    def answer_one(self) -> bool:
        query = self.client.get("/api/next").json()["query"]
        if query is None:
            return False
        self.post(query["id"], self.answer_for(query["id"], query["length"]))
        return True

    def answer_while(self, trainer_process, *, kill_after: int | None = None) -> int:
        """Answers until the trainer exits (or is killed once ``kill_after`` answers are acknowledged)."""
        while True:
            status = exited(trainer_process)
            if status is not None:
                return status
            if kill_after is not None and len(self.acknowledged) >= kill_after:
                os.kill(trainer_process.pid, signal.SIGKILL)
                return exited(trainer_process, block=True)
            if not self.answer_one():
                time.sleep(0.002)


@pytest.fixture
def app_client():
    def make(run_dir):
        app = create_app(QueryQueue(run_dir), renderer=FakeRenderer(), prerender=0, start_renderer=False)
        return TestClient(app, headers={"X-Labeller": "person"})

    return make


# -- the invariant -------------------------------------------------------------------------------
def check_run(run_dir: Path, person: Person) -> dict:
    """Every acknowledged label stored once and unchanged, nothing else stored, the budget kept, the run done."""
    buffer = PreferenceBuffer(BUDGET, path=run_dir / "preferences")
    ids = buffer.query_ids
    assert len(ids) == len(set(ids)), "a label is stored twice"
    labelled = {qid: body for qid, body in person.acknowledged.items() if body["preference"] != "skip"}
    lost = sorted(set(labelled) - set(ids))
    assert not lost, f"{len(lost)} acknowledged label(s) not stored"
    assert set(ids) == set(labelled), "the buffer holds a label no one gave"
    stored = buffer[:] if len(buffer) else None
    value = {"left": 0.0, "right": 1.0, "equal": 0.5}
    for i, qid in enumerate(ids):
        body = labelled[qid]
        assert stored["preference"][i].item() == value[body["preference"]]
        for s in (0, 1):
            assert stored[f"segment_{s}", "explanation"][i].tolist() == body[f"explanation_{s}"]
    queue = QueryQueue(run_dir)
    counts = queue.counts()
    assert counts["total"] <= BUDGET, f"{counts['total']} queries published for a budget of {BUDGET}"
    assert counts["pending"] == 0 and counts["labelled"] == counts["consumed"] == len(ids)
    assert queue.run_state()["finished"]
    saved = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert saved["state"]["finished"] and saved["feedback"]["schedule"]["queries_asked"] == BUDGET
    assert saved["feedback"]["schedule"]["rounds"] == BUDGET // PER_ROUND
    return counts


def refuses_withdrawn(run_dir: Path, client: TestClient) -> None:
    """After the run, an answer to a query it withdrew is refused before anything is stored."""
    with sqlite3.connect(QueryQueue(run_dir).path) as conn:
        row = conn.execute("SELECT qid, length FROM queries WHERE withdrawn IS NOT NULL LIMIT 1").fetchone()
    if row is None:
        return
    r = client.post(f"/api/queries/{row[0]}/label", json={"preference": "left"})
    assert r.status_code == 410 and "no more labels" in r.json()["error"]["message"]
    assert QueryQueue(run_dir).label(row[0]) is None


def run_to_the_end(run_dir: Path, policy: str, person: Person, *, kill_at=None, kill_after=None) -> int:
    """The trainer, killed once as asked, answers while it is down, then resumed until it finishes."""
    first = person.answer_while(start_trainer(run_dir, policy, kill_at), kill_after=kill_after)
    kills = int(first != 0)
    assert first in (0, -signal.SIGKILL), f"the trainer failed (status {first}); its traceback is above"
    while first != 0:
        for _ in range(2):  # the person goes on while the trainer is down
            person.answer_one()
        first = person.answer_while(start_trainer(run_dir, policy))
        assert first == 0, f"the resumed trainer failed (status {first}); its traceback is above"
    return kills


def report(name: str, cases: int, persons: list[Person]) -> None:
    acknowledged = sum(len(p.acknowledged) for p in persons)
    print(
        f"\n{name}: {cases} runs; {acknowledged} answers acknowledged, all stored once "
        f"(lost 0, duplicated 0); {sum(p.refused for p in persons)} refused before storing (410)"
    )


# -- the sweeps ----------------------------------------------------------------------------------
def sweep_file_operations(tmp_path, app_client, policy: str, stride: int = 1) -> None:
    """The trainer killed at its k-th file operation, k = 1, 1 + stride, ... until a run completes first."""
    persons, k = [], 1
    while True:
        run_dir = tmp_path / f"{policy}-kill-{k}"
        with app_client(run_dir) as client:
            person = Person(client)
            killed = run_to_the_end(run_dir, policy, person, kill_at=k)
            check_run(run_dir, person)
            refuses_withdrawn(run_dir, client)
        persons.append(person)
        if not killed:
            break
        k += stride
        assert k < 600, "the run never completed"
    report(
        f"trainer ({policy}) killed at file operations 1 to {k - stride} (every {stride}), then completed "
        f"before operation {k}",
        len(persons),
        persons,
    )


def test_a_trainer_killed_at_every_fifth_file_operation_stores_every_acknowledged_label_once(tmp_path, app_client):
    """A fifth of the kill points in the default run; every one of them, for every policy, in the slow test."""
    sweep_file_operations(tmp_path, app_client, "wait", stride=5)


@pytest.mark.slow  # ~100 kill points each, about a second apiece
@pytest.mark.parametrize("policy", list(POLICIES))
def test_a_trainer_killed_at_every_file_operation_stores_every_acknowledged_label_once(tmp_path, app_client, policy):
    sweep_file_operations(tmp_path, app_client, policy)


@pytest.mark.parametrize("policy", list(POLICIES))
def test_a_trainer_killed_after_each_answer_resumes_and_stores_every_acknowledged_label_once(
    tmp_path, app_client, policy
):
    """The issue's table: killed with a round waiting and 0 answered, after j answers (more given while it is
    down), right after a round's last answer, after the last; and killed four times in one run."""
    persons = []
    for j in range(BUDGET + 1):
        run_dir = tmp_path / f"after-{j}"
        with app_client(run_dir) as client:
            person = Person(client)
            run_to_the_end(run_dir, policy, person, kill_after=j)
            check_run(run_dir, person)
        persons.append(person)
    run_dir = tmp_path / "four-kills"
    with app_client(run_dir) as client:
        person = Person(client)
        for j in (1, 3, 5, 7):
            status = person.answer_while(start_trainer(run_dir, policy), kill_after=j)
            assert status in (0, -signal.SIGKILL)
            person.answer_one()
        assert person.answer_while(start_trainer(run_dir, policy)) == 0
        check_run(run_dir, person)
    persons.append(person)
    report(f"trainer ({policy}) killed after each answer, and 4 times in one run", len(persons), persons)


_APP_CHILD = """
import json, os, signal, sqlite3, sys
from fastapi.testclient import TestClient
from torchrl_annopref.human.testing import FakeRenderer
from torchrl_annopref.human import QueryQueue, create_app
run_dir, qid, body, after = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), sys.argv[4] == "after"

class Connection(sqlite3.Connection):
    def execute(self, sql, *args):
        commit = sql.strip().upper() == "COMMIT"
        if commit and not after:
            os.kill(os.getpid(), signal.SIGKILL)
        result = super().execute(sql, *args)
        if commit:
            os.kill(os.getpid(), signal.SIGKILL)
        return result

app = create_app(QueryQueue(run_dir), renderer=FakeRenderer(), prerender=0, start_renderer=False)
connect = sqlite3.connect
sqlite3.connect = lambda *a, **kw: connect(*a, factory=Connection, **kw)
with TestClient(app, headers={"X-Labeller": "person"}) as client:
    print(client.post(f"/api/queries/{qid}/label", json=body).status_code)
"""


def _post_in_a_child(run_dir: Path, qid: str, body: dict, kill_after_commit: bool) -> int | None:
    """POSTs one label through the app in a child process SIGKILLed at its first SQLite COMMIT, before or after it
    runs; returns the status code the client got, or None (no reply: not acknowledged). A fresh interpreter, not a
    fork: a fork of this test process inherits its threads' locks."""
    import subprocess
    import sys

    child = subprocess.run(
        [
            sys.executable,
            "-c",
            _APP_CHILD,
            str(run_dir),
            qid,
            json.dumps(body),
            "after" if kill_after_commit else "before",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=Path(__file__).parent,
        env={**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]), str(Path(__file__).parent)])},
    )
    assert child.returncode in (0, -signal.SIGKILL), f"the app's child failed:\n{child.stderr[-3000:]}"
    return int(child.stdout.split()[-1]) if child.returncode == 0 else None


def test_an_app_killed_before_or_after_a_labels_commit_loses_nothing_and_the_retry_says_saved(tmp_path, app_client):
    """The app killed at its write of a label, before or after the commit: no reply, so the page retries; the retry
    stores the label (before) or finds it stored and says saved, 200 (after); the run then stores it once."""
    for kill_after_commit in (False, True):
        run_dir = tmp_path / f"after-commit-{kill_after_commit}"
        trainer_process = start_trainer(run_dir, "wait")
        with app_client(run_dir) as client:
            person = Person(client)
            while (query := client.get("/api/next").json()["query"]) is None:
                time.sleep(0.002)
            qid, body = (
                query["id"],
                {
                    "preference": "right",
                    "explanation_0": [True] + [False] * (SEGMENT - 1),
                    "explanation_1": [False] * SEGMENT,
                },
            )
            assert _post_in_a_child(run_dir, qid, body, kill_after_commit) is None  # killed before replying
            stored = QueryQueue(run_dir).label(qid)
            assert (stored is not None) == kill_after_commit
            retry = person.post(qid, body)
            assert retry.status_code == (200 if kill_after_commit else 201), retry.text
            assert retry.json()["label"]["choice"] == "right"
            assert person.answer_while(trainer_process) == 0
            check_run(run_dir, person)
            other = client.post(f"/api/queries/{qid}/label", json={"preference": "left"})
            assert other.status_code == 409  # another answer to it is still a conflict


def test_answers_beyond_the_stores_room_are_refused_before_they_are_stored(tmp_path, app_client):
    """A store already holding labels from before: the app accepts only as many answers as it has room for."""
    run_dir = tmp_path / "run"
    buffer = PreferenceBuffer(4, path=run_dir / "preferences")
    teacher = HumanTeacher(run_dir, buffer=buffer, wait=False)
    queries = TensorDict(
        {
            f"segment_{s}": {"observation": torch.randn(6, SEGMENT, 3), "action": torch.rand(6, SEGMENT, 1)}
            for s in (0, 1)
        },
        [6],
    )
    teacher.label_round(queries, 0)  # publishes 6 queries for a store with room for 4
    with app_client(run_dir) as client:
        person = Person(client)
        for qid in QueryQueue(run_dir).round_ids(0):
            person.post(qid, {"preference": "left"})
        assert len(person.acknowledged) == 4 and person.refused == 2
        assert client.get("/api/status").json()["pending"] == 2
        assert len(teacher.collect()) == 4 and len(buffer) == 4
        teacher.finish()
        assert client.get("/api/next").json() == {
            "query": None,
            "status": {**QueryQueue(run_dir).counts(), "finished": True},
        }


# -- the recipe itself, killed as the table did -------------------------------------------
RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "sac_annopref.py"


def _recipe(run_dir: Path, *overrides: str):
    import subprocess
    import sys

    from test_recipe import TINY, checkout_env

    args = [
        sys.executable,
        str(RECIPE),
        *TINY,
        f"run_dir={run_dir}",
        "feedback.teacher=human",
        "feedback.human.poll_interval=0.02",
        *overrides,
    ]
    return subprocess.Popen(args, env=checkout_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


@pytest.mark.slow  # each scenario runs the recipe two to five times in a subprocess: ~1 min each
@pytest.mark.parametrize(
    "kills",
    [(0,), (2,), (4,), (1, 3, 5, 7)],
    ids=["round waiting, 0 answered", "2 answered", "after round 1's last answer", "4 kills in one run"],
)
def test_the_recipe_killed_while_a_human_round_waits_resumes_and_stores_every_answer_once(tmp_path, app_client, kills):
    """``recipes/sac_annopref.py feedback.teacher=human`` (3 rounds of 4, ``feedback.max=12``) SIGKILLed after the
    person's j-th acknowledged answer, two answers given while it is down, then ``resume=true`` until it ends."""
    run_dir = tmp_path / "run"
    with app_client(run_dir) as client:
        person = Person(client)
        for j in kills:
            proc = _recipe(run_dir, *(["resume=true"] if person.acknowledged else []))
            while (
                proc.poll() is None
                and len(person.acknowledged) < j
                or (j == 0 and proc.poll() is None and client.get("/api/next").json()["query"] is None)
            ):
                if j and not person.answer_one():
                    time.sleep(0.02)
            proc.kill()
            proc.wait()
            person.answer_one()
            person.answer_one()
        proc = _recipe(run_dir, "resume=true")
        while proc.poll() is None:
            if not person.answer_one():
                time.sleep(0.02)
        assert proc.returncode == 0, proc.stderr.read().decode()[-3000:]
        buffer = PreferenceBuffer(12, path=run_dir / "preferences")
        labelled = {q for q, body in person.acknowledged.items() if body["preference"] != "skip"}
        assert sorted(buffer.query_ids) == sorted(labelled), "an acknowledged label is not stored once"
        counts = QueryQueue(run_dir).counts()
        assert counts["total"] <= 12 and counts["pending"] == 0 and QueryQueue(run_dir).run_state()["finished"]


def test_the_recipe_publishes_proposed_marks_from_its_second_round_and_records_each_answers_cost(tmp_path, app_client):
    """``feedback.human.propose_marks=true``: round 1 has no proposals, rounds 2 and 3 one mark per segment (10 % of
    10 steps); the person keeps what is proposed, and every stored answer has its cost."""
    run_dir = tmp_path / "run"
    with app_client(run_dir) as client:
        proc = _recipe(run_dir, "feedback.human.propose_marks=true")
        kept = 0
        while proc.poll() is None:
            query = client.get("/api/next").json()["query"]
            if query is None:
                time.sleep(0.02)
                continue
            marks = query["proposals"] or [[t == 0 for t in range(query["length"])]] * 2
            kept += query["proposals"] is not None
            client.post(
                f"/api/queries/{query['id']}/label",
                json={"preference": "left", "explanation_0": marks[0], "explanation_1": marks[1], "toggles": 0},
            )
        assert proc.returncode == 0, proc.stderr.read().decode()[-3000:]
    queue = QueryQueue(run_dir)
    for r, proposed in ((0, False), (1, True), (2, True)):
        for qid in queue.round_ids(r):
            proposals = queue.get(qid)["proposals"]
            assert (proposals is not None) == proposed
            if proposed:
                assert [sum(p) for p in proposals] == [1, 1]
    costs = queue.label_costs()
    assert len(costs) == 12 and kept == 8 and all(c["seconds"] is not None and c["seconds"] >= 0 for c in costs)
    assisted = [c for c in costs if c["proposals_shown"]]
    assert len(assisted) == 8 and all(c["proposals_kept"] == 2 and c["marks_added"] == 0 for c in assisted)
