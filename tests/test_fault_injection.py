"""Killed at every file operation: the label store's save, the recipe's checkpoint, the queue's commit.

Each scenario runs one operation (a buffer's ``extend``, ``loads`` and ``load_state_dict`` into a durable
buffer, ``dumps``, ``Checkpointer.save``, ``QueryQueue.consume`` into a buffer, a feedback round and its
checkpoint) in a forked child that SIGKILLs itself at its
k-th file operation, for k = 1, 2, ... until the operation completes before reaching k. After every
kill the state is reopened as the recipe does (``PreferenceBuffer(capacity, path=...)``,
``QueryQueue(run_dir)``, ``Checkpointer.load``) and checked: every acknowledged label is there exactly
once, nothing of the interrupted write half-appears, the resumed operation stores nothing twice (nor
asks a stored label's teacher again, beyond a scripted round drawn and dropped), and the next save
leaves no leftovers. Each scenario prints its figures (``-s`` shows them;
docs/label_store.md quotes them).

Counted as file operations (wrapped in the child only): ``os.open`` for writing, ``os.write`` (a
kill there first writes half of the bytes: a torn write), ``os.fsync``, ``os.replace``,
``os.rename``, ``os.unlink``, ``os.remove``, ``os.rmdir``, ``os.mkdir``, ``shutil.rmtree``,
``open()`` for writing and SQLite's ``COMMIT``. A SIGKILL loses nothing the kernel accepted; a power
cut can also lose what was not fsynced, which these tests cannot emulate (the fsyncs are in
torchrl_annopref/data/durable.py).
"""

from __future__ import annotations

import builtins
import collections
import functools
import io
import itertools
import multiprocessing
import os
import re
import shutil
import signal
import sqlite3
import traceback
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from conftest import make_queries
from recipes.checkpoint import Checkpointer, make_replay_buffer
from test_preference_buffer import write_format_1
from torchrl_annopref import (
    AnnotatedPreferenceLoss,
    PreferenceBuffer,
    PreferenceFeedback,
    RewardModelEnsemble,
    ScriptedTeacher,
    TrajectoryBuffer,
)
from torchrl_annopref.human.queue import QueryQueue

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="the kills run in forked children")

CAPACITY = 40
_OS_CALLS = ("fsync", "replace", "rename", "unlink", "remove", "rmdir", "mkdir")


@pytest.fixture(autouse=True)
def _no_disk_flush(monkeypatch):
    """A SIGKILL loses nothing the kernel accepted, so here fsync only counts (as a kill point); flushing
    to the disk each time would make these tests several times slower and prove nothing more."""
    monkeypatch.setattr(os, "fsync", lambda fd: None)


def _kill_at(k: int) -> None:
    """Makes this process SIGKILL itself at its k-th file operation from now on."""
    calls = 0

    def hit(torn=None):
        nonlocal calls
        calls += 1
        if calls == k:
            if torn is not None:
                torn()
            os.kill(os.getpid(), signal.SIGKILL)

    def counted(function):
        @functools.wraps(function)
        def wrapper(*args, **kwargs):
            hit()
            return function(*args, **kwargs)

        return wrapper

    for name in _OS_CALLS:
        setattr(os, name, counted(getattr(os, name)))
    shutil.rmtree = counted(shutil.rmtree)
    real_os_open, real_write, real_open = os.open, os.write, builtins.open

    def os_open(path, flags, *args, **kwargs):
        if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
            hit()
        return real_os_open(path, flags, *args, **kwargs)

    def write(fd, data):
        hit(torn=lambda: real_write(fd, bytes(data)[: len(data) // 2]))
        return real_write(fd, data)

    def open_for_writing(file, mode="r", *args, **kwargs):
        if set(mode) & set("wax+"):
            hit()
        return real_open(file, mode, *args, **kwargs)

    os.open, os.write = os_open, write
    builtins.open = io.open = open_for_writing

    class Connection(sqlite3.Connection):
        def execute(self, sql, *args):
            if sql.strip().upper() == "COMMIT":
                hit()
            return super().execute(sql, *args)

    connect = sqlite3.connect
    sqlite3.connect = lambda *args, **kwargs: connect(*args, factory=Connection, **kwargs)


def _completes_before(k: int, operation) -> bool:
    """Runs ``operation()`` in a forked child killed at its k-th file operation; True if it finished first."""
    pid = os.fork()
    if pid == 0:
        status = 1
        try:
            # TorchRL sets 'spawn', under which every storage's mp.Value registers a named semaphore
            # with the resource tracker; a killed child would leave them to it (and a warning at exit).
            multiprocessing.set_start_method("fork", force=True)
            torch.set_num_threads(1)
            _kill_at(k)
            operation()
            status = 0
        except BaseException:  # noqa: BLE001 - the forked child reports any failure, then exits
            traceback.print_exc()
        finally:
            os._exit(status)
    _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status):
        assert os.WTERMSIG(status) == signal.SIGKILL
        return False
    assert os.WEXITSTATUS(status) == 0, f"the operation failed in the child (k={k}); its traceback is above"
    return True


def sweep(tmp_path: Path, template: Path, operation, check) -> list:
    """For k = 1, 2, ...: a copy of ``template``, ``operation(copy)`` killed at its k-th file operation,
    ``check(copy, completed)``; until the operation completes. Returns the checks' outcomes, in k order."""
    outcomes = []
    for k in itertools.count(1):
        case = tmp_path / f"kill-{k}"
        shutil.copytree(template, case)
        completed = _completes_before(k, functools.partial(operation, case))
        outcomes.append(check(case, completed))
        if completed:
            return outcomes
        assert k < 400, "the operation never completed"


def report(name: str, outcomes: list, lost: int, duplicated: int) -> None:
    counts = {o: outcomes.count(o) for o in dict.fromkeys(outcomes)}
    print(
        f"\n{name}: killed at each of {len(outcomes) - 1} file operations, then completed; "
        f"reopened as {counts}; labels lost {lost}, duplicated {duplicated}"
    )


def same(a: TensorDict, b: TensorDict) -> bool:
    return (
        a.batch_size == b.batch_size
        and set(a.keys(True, True)) == set(b.keys(True, True))
        and all(torch.equal(a[k], b[k]) for k in a.keys(True, True))
    )


def rows_of(*batches) -> TensorDict:
    return torch.cat(list(batches))


def counts_against(stored: TensorDict | None, expected: TensorDict) -> tuple[int, int]:
    """(rows of ``expected`` missing from ``stored``, rows stored more often than expected), rows told apart
    by their two segments' observations."""

    def keys(rows):
        return collections.Counter(
            bytes(rows[i]["segment_0", "observation"].numpy()) + bytes(rows[i]["segment_1", "observation"].numpy())
            for i in range(len(rows))
        )

    have, want = keys(stored) if stored is not None else collections.Counter(), keys(expected)
    return sum((want - have).values()), sum((have - want).values())


# -- the label store ----------------------------------------------------------------------------
def _new_labels():
    return make_queries(5, seed=11, env_reward=True)


def _store_sweep(tmp_path, template, stored_before, name, write=lambda buffer, new: buffer.extend(new)):
    """``write(buffer, new)`` (default: ``extend``) on the store at ``template/labels`` holding ``stored_before``
    (None: no store yet), ``new`` one batch."""
    new = _new_labels()
    after = new if stored_before is None else rows_of(stored_before, new)
    later = make_queries(2, seed=12, env_reward=True)
    totals = {"lost": 0, "duplicated": 0}

    def check(case, completed):
        buffer = PreferenceBuffer(CAPACITY, path=case / "labels")  # as the recipe reopens it
        stored = buffer[:] if len(buffer) else None
        if stored_before is not None:
            totals["lost"] += counts_against(stored, stored_before)[0]  # acknowledged rows missing
        totals["duplicated"] += counts_against(stored, after)[1]
        if stored is None or (stored_before is not None and same(stored, stored_before)):
            outcome = "previous copy"
            assert not completed, "a completed extend must be stored"
        else:
            assert same(stored, after), "the store holds neither the previous copy nor the new one"
            outcome = "new copy"
        # The next save keeps everything found and leaves only the store's own files.
        buffer.extend(later)
        expected = rows_of(*[t for t in (stored, later) if t is not None])
        assert same(PreferenceBuffer(CAPACITY, path=case / "labels")[:], expected)
        assert os.listdir(case) == ["labels"], f"leftovers beside the store: {os.listdir(case)}"
        data = sorted(os.listdir(case / "labels"))
        assert len(data) == 2 and data[1] == "preference_buffer.json" and data[0].startswith("labels-"), data
        return outcome

    outcomes = sweep(
        tmp_path, template, lambda case: write(PreferenceBuffer(CAPACITY, path=case / "labels"), new), check
    )
    assert outcomes[-1] == "new copy" and "previous copy" in outcomes
    report(name, outcomes, **totals)
    assert totals == {"lost": 0, "duplicated": 0}


def test_a_save_killed_anywhere_leaves_the_previous_or_the_new_copy(tmp_path):
    template = tmp_path / "template"
    buffer = PreferenceBuffer(CAPACITY, path=template / "labels")
    first, second = make_queries(4, seed=1, env_reward=True), make_queries(3, seed=2, env_reward=True)
    buffer.extend(first)
    buffer.extend(second)
    _store_sweep(tmp_path, template, rows_of(first, second), "PreferenceBuffer.extend (store of 7)")


def test_the_first_save_killed_anywhere_leaves_no_store_or_the_new_one(tmp_path):
    (tmp_path / "template").mkdir()
    _store_sweep(tmp_path, tmp_path / "template", None, "PreferenceBuffer.extend (first save)")


def test_loads_into_a_durable_buffer_killed_anywhere_leaves_no_store_or_the_new_one(tmp_path):
    source = PreferenceBuffer(CAPACITY)  # written here, outside the copies the child works on
    source.extend(_new_labels())
    source.dumps(tmp_path / "source")
    (tmp_path / "template").mkdir()
    _store_sweep(
        tmp_path,
        tmp_path / "template",
        None,
        "PreferenceBuffer.loads into a durable buffer",
        lambda buffer, new: buffer.loads(tmp_path / "source"),
    )


def test_load_state_dict_into_a_durable_buffer_killed_anywhere_leaves_no_store_or_the_new_one(tmp_path):
    source = PreferenceBuffer(CAPACITY)
    source.extend(_new_labels())
    state = source.state_dict()
    (tmp_path / "template").mkdir()
    _store_sweep(
        tmp_path,
        tmp_path / "template",
        None,
        "PreferenceBuffer.load_state_dict into a durable buffer",
        lambda buffer, new: buffer.load_state_dict(state),
    )


def _dumps_sweep(tmp_path, template, before, name):
    """``dumps`` of a buffer of 9 labels to ``template/copy``, which holds ``before`` (None: nothing)."""
    buffer = PreferenceBuffer(CAPACITY)
    buffer.extend(rows_of(make_queries(4, seed=21), make_queries(5, seed=22)), query_ids=[f"q{i}" for i in range(9)])

    def check(case, completed):
        try:
            stored = PreferenceBuffer.load(case / "copy")
        except FileNotFoundError:
            assert before is None and not completed
            outcome = "no copy"
        else:
            if before is not None and same(stored[:], before):
                assert not completed, "a completed dumps must be stored"
                outcome = "previous copy"
            else:
                assert same(stored[:], buffer[:]) and stored.query_ids == buffer.query_ids, "neither copy"
                outcome = "new copy"
        buffer.dumps(case / "copy")  # dumping again completes and leaves only the store's files
        assert same(PreferenceBuffer.load(case / "copy")[:], buffer[:])
        assert os.listdir(case) == ["copy"], f"leftovers beside the copy: {os.listdir(case)}"
        data = sorted(os.listdir(case / "copy"))
        assert len(data) == 2 and data[1] == "preference_buffer.json" and data[0].startswith("labels-"), data
        return outcome

    outcomes = sweep(tmp_path, template, lambda case: buffer.dumps(case / "copy"), check)
    assert outcomes[-1] == "new copy" and len(set(outcomes)) == 2
    report(name, outcomes, lost=0, duplicated=0)


def test_dumps_killed_anywhere_leaves_no_copy_or_the_new_one(tmp_path):
    (tmp_path / "template").mkdir()
    _dumps_sweep(tmp_path, tmp_path / "template", None, "PreferenceBuffer.dumps (new folder)")


def test_dumps_over_a_store_killed_anywhere_leaves_the_previous_or_the_new_copy(tmp_path):
    old = PreferenceBuffer(CAPACITY)
    old.extend(make_queries(3, seed=23))
    old.dumps(tmp_path / "template" / "copy")
    _dumps_sweep(tmp_path, tmp_path / "template", old[:], "PreferenceBuffer.dumps (over a store of 3)")


@pytest.mark.slow  # a one-time upgrade, 30-odd kill points through TorchRL's many files: ~10 s
def test_upgrading_a_format_1_store_killed_anywhere_keeps_its_labels(tmp_path):
    old = make_queries(6, seed=3, env_reward=True)
    write_format_1(tmp_path / "template" / "labels", old, CAPACITY)
    _store_sweep(tmp_path, tmp_path / "template", old, "PreferenceBuffer.extend (format 1 store upgraded)")


# -- the labelling queue's commit ----------------------------------------------------------------
def pending(n, seed):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({}, batch_size=[n])
    for seg in ("segment_0", "segment_1"):
        td[seg, "observation"] = torch.randn(n, 6, 4, generator=g)
        td[seg, "action"] = torch.randn(n, 6, 2, generator=g)
        td[seg, "env_reward"] = torch.randn(n, 6, generator=g)
    return td


def test_consume_killed_anywhere_stores_each_label_exactly_once(tmp_path):
    template = tmp_path / "template"
    queue = QueryQueue(template)
    published = {}

    def publish_and_label(n, seed, skip):
        queries = pending(n, seed)
        qids = queue.publish(queries)
        for i, qid in enumerate(qids):
            queue.add_label(qid, "skip" if i == skip else ("left", "right", "equal")[i % 3], labeller="x")
            if i != skip:
                published[qid] = queries[i]
        return [q for i, q in enumerate(qids) if i != skip]

    consumed_before = publish_and_label(5, 0, skip=1)
    queue.consume(buffer=PreferenceBuffer(CAPACITY, path=template / "preferences"))
    waiting = publish_and_label(6, 1, skip=4)
    every = consumed_before + waiting
    labelled = torch.stack([published[qid] for qid in every])
    totals = {"lost": 0, "duplicated": 0}

    def check(case, completed):
        queue = QueryQueue(case)
        buffer = PreferenceBuffer(CAPACITY, path=case / "preferences")
        consumed = queue.counts()["consumed"]
        outcome = {(4, 4): "before the consume", (9, 4): "stored, not committed", (9, 9): "committed"}[
            (len(buffer), consumed)
        ]
        assert not completed or outcome == "committed"
        queue.consume(buffer=buffer)  # the resumed run's next consume
        lost, duplicated = counts_against(buffer[:] if len(buffer) else None, labelled)
        totals["lost"] += lost
        totals["duplicated"] += duplicated
        assert (lost, duplicated) == (0, 0)
        ids = buffer.query_ids
        assert ids == every and queue.counts()["consumed"] == len(every)
        assert len(PreferenceBuffer(CAPACITY, path=case / "preferences")) == len(every)
        for row, qid in enumerate(ids):  # each label beside its own query's data
            assert torch.equal(
                buffer[row : row + 1]["segment_0", "observation"][0], published[qid]["segment_0", "observation"]
            )
        again = queue.consume(buffer=buffer)
        assert again.shape == (0,) and len(buffer) == len(every)
        return outcome

    outcomes = sweep(
        tmp_path,
        template,
        lambda case: QueryQueue(case).consume(buffer=PreferenceBuffer(CAPACITY, path=case / "preferences")),
        check,
    )
    assert {"before the consume", "stored, not committed", "committed"} <= set(outcomes)
    report("QueryQueue.consume(buffer=...)", outcomes, **totals)
    assert totals == {"lost": 0, "duplicated": 0}


# -- the recipe's checkpoint ----------------------------------------------------------------------
CFG = SimpleNamespace(replay_buffer=SimpleNamespace(size=200), optim=SimpleNamespace(batch_size=8))


def transitions(n, start):
    return TensorDict(
        {
            "observation": torch.arange(start, start + n, dtype=torch.float32).unsqueeze(-1).expand(n, 3),
            "next": {"reward": torch.randn(n, 1)},
        },
        [n],
    )


class Part(nn.Linear):
    """Stands for the agent and the state-entropy statistics: what a checkpoint stores of them is a state dict."""

    def __init__(self, value=0.0):
        super().__init__(2, 2)
        nn.init.constant_(self.weight, value)


def test_a_checkpoint_killed_anywhere_resumes_from_the_previous_or_the_new_one(tmp_path):
    template = tmp_path / "template"
    replay = make_replay_buffer(CFG)
    replay.extend(transitions(40, 0))
    Checkpointer(template).save({"step": 40}, Part(1.0), Part(), None, replay)

    def resume(case, replay):
        agent = Part()
        state = Checkpointer(case).load(CFG, agent, Part(), None, replay)
        return state, agent

    def operation(case):
        replay = make_replay_buffer(CFG)
        state, agent = resume(case, replay)
        replay.extend(transitions(20, 40))
        nn.init.constant_(agent.weight, 2.0)
        Checkpointer(case).save({"step": 60}, agent, Part(), None, replay)

    def check(case, completed):
        replay = make_replay_buffer(CFG)
        state, agent = resume(case, replay)
        outcome = {40: "previous checkpoint", 60: "new checkpoint"}[state["step"]]
        assert not completed or outcome == "new checkpoint"
        assert len(replay) == state["step"] and torch.equal(
            replay[:]["observation"][:, 0], torch.arange(state["step"]).float()
        )
        assert torch.all(agent.weight == (1.0 if state["step"] == 40 else 2.0))
        Checkpointer(case).save({"step": state["step"]}, agent, Part(), None, replay)  # the next save cleans up
        assert sorted(os.listdir(case)) == ["checkpoint.pt", "replay_buffer"]
        assert len(os.listdir(case / "replay_buffer")) == 1
        return outcome

    outcomes = sweep(tmp_path, template, operation, check)
    assert outcomes[-1] == "new checkpoint" and "previous checkpoint" in outcomes
    report("Checkpointer.save", outcomes, lost=0, duplicated=0)


def test_a_replay_buffer_changed_on_disk_is_refused_by_name_and_left_as_it_is(tmp_path):
    """What a kill cannot do, a disk fault or a hand can: the checkpoint's SHA-256 of each replay file
    catches a changed byte, a truncation and a missing file before anything is loaded."""
    replay = make_replay_buffer(CFG)
    replay.extend(transitions(40, 0))
    Checkpointer(tmp_path / "run").save({"step": 40}, Part(1.0), Part(), None, replay)
    folder = next((tmp_path / "run" / "replay_buffer").iterdir())
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    data_file = max(files, key=lambda p: p.stat().st_size)
    damages = {
        "changed since it was written": lambda p: p.write_bytes(p.read_bytes()[:-1] + b"\x01"),
        "truncated": lambda p: p.write_bytes(p.read_bytes()[:-8]),
        "missing": os.remove,
    }
    for damage, do in damages.items():
        case = tmp_path / damage
        shutil.copytree(tmp_path / "run", case)
        damaged = case / "replay_buffer" / folder.name / data_file.relative_to(folder)
        do(damaged)
        before = {p: p.read_bytes() for p in case.rglob("*") if p.is_file()}
        agent = Part()
        message = "missing" if damage == "missing" else "changed since it was written"
        with pytest.raises(ValueError, match=re.escape(f"{data_file.relative_to(folder).as_posix()} ({message})")):
            Checkpointer(case).load(CFG, agent, Part(), None, make_replay_buffer(CFG))
        assert torch.all(agent.weight == 0.0)  # nothing loaded into the parts either
        assert {p: p.read_bytes() for p in case.rglob("*") if p.is_file()} == before
    replay = make_replay_buffer(CFG)
    Checkpointer(tmp_path / "run").load(CFG, Part(), Part(), None, replay)  # the intact copy loads
    assert torch.equal(replay[:]["observation"][:, 0], torch.arange(40).float())


# -- a feedback round and its checkpoint, as the recipe runs them -----------------------------------
class CountingTeacher(ScriptedTeacher):
    calls = 0

    def __call__(self, queries):
        CountingTeacher.calls += 1
        return super().__call__(queries)


def episode_batch(start, frames=40):
    g = torch.Generator().manual_seed(start)
    obs = torch.randn(frames, 3, generator=g)
    done = (torch.arange(start, start + frames) % 20 == 19).unsqueeze(-1)
    return TensorDict(
        {
            "observation": obs,
            "action": torch.rand(frames, 1, generator=g),
            "next": {"reward": obs[:, :1], "done": done},
        },
        [frames],
    )


def recipe_parts(run_dir):
    """What the recipe builds before it resumes: the durable preference buffer, the feedback component."""
    buffer = PreferenceBuffer(12, path=run_dir / "preferences")
    loss = AnnotatedPreferenceLoss(RewardModelEnsemble(3, 1, num_members=2, num_cells=8, depth=1, seed=0))
    feedback = PreferenceFeedback(
        TrajectoryBuffer(10, segment_length=5, seed=0),
        loss,
        buffer,
        CountingTeacher.from_preset("oracle", seed=0),
        every=40,
        max_queries=12,
        per_round=4,
        max_epochs=1,
        seed=0,
    )
    return buffer, feedback


def test_a_round_and_its_checkpoint_killed_anywhere_ask_and_store_nothing_twice(tmp_path):
    template = tmp_path / "template"
    buffer, feedback = recipe_parts(template)
    replay = make_replay_buffer(CFG)
    for start in (0, 40):
        replay.extend(transitions(40, start))
        feedback.extend(episode_batch(start))
        if start == 0:
            feedback.run_round()
    assert feedback.round_due and len(buffer) == 4  # round 2 is due: the recipe checkpoints, then runs it
    Checkpointer(template).save({"step": 80}, Part(), Part(), feedback, replay)

    def resumed_round(case):
        """The recipe's resume: reopen, load the checkpoint, run the due round, checkpoint it."""
        buffer, feedback = recipe_parts(case)
        replay = make_replay_buffer(CFG)
        state = Checkpointer(case).load(CFG, Part(), Part(), feedback, replay)
        found = len(buffer)
        if feedback.round_due:
            feedback.run_round()
            Checkpointer(case).save({"step": 80, "rounds": feedback.rounds}, Part(), Part(), feedback, replay)
        return state, found, buffer, feedback

    reference = tmp_path / "uninterrupted"
    shutil.copytree(template, reference)
    uninterrupted = resumed_round(reference)[2][:]
    totals = {"lost": 0, "duplicated": 0}

    def check(case, completed):
        CountingTeacher.calls = 0
        state, found, buffer, feedback = resumed_round(case)
        outcome = (
            "round checkpointed"
            if "rounds" in state
            else "labels stored, round not checkpointed"
            if found == 8
            else "before the labels"
        )
        assert not completed or outcome == "round checkpointed"
        # Unless the round is checkpointed, the scripted teacher is called once: to label it, or, when its labels
        # were stored, to make its draws again and drop them (PreferenceFeedback); what is stored is checked below.
        assert CountingTeacher.calls == (0 if outcome == "round checkpointed" else 1)
        lost, duplicated = counts_against(buffer[:], uninterrupted)
        totals["lost"] += lost
        totals["duplicated"] += duplicated
        # Exact resume: the labels an uninterrupted run stores, each once, and its counters.
        assert same(buffer[:], uninterrupted)
        assert feedback.labels_counted == feedback.queries_asked == 8 and feedback.rounds == 2
        return outcome

    outcomes = sweep(tmp_path, template, lambda case: resumed_round(case), check)
    assert {"before the labels", "labels stored, round not checkpointed", "round checkpointed"} <= set(outcomes)
    report("feedback round + Checkpointer.save", outcomes, **totals)
    assert totals == {"lost": 0, "duplicated": 0}


# -- durability beyond a kill: what is fsynced before each commit -----------------------------------
@pytest.fixture
def synced(monkeypatch):
    """Records ("fsync", path) and ("replace", src, dst) in order (paths through /proc/self/fd: Linux)."""
    if not os.path.isdir("/proc/self/fd"):
        pytest.skip("needs /proc/self/fd to name an fsynced descriptor")
    events, fsync, replace = [], os.fsync, os.replace
    monkeypatch.setattr(
        os, "fsync", lambda fd: (events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"))), fsync(fd))[1]
    )
    monkeypatch.setattr(
        os, "replace", lambda src, dst: (events.append(("replace", str(src), str(dst))), replace(src, dst))[1]
    )
    return events


def assert_committed_durably(events, destination: Path, written: list[Path]):
    """Every file in ``written`` is fsynced before the rename onto ``destination``, its folder after."""
    commit = next(i for i, e in enumerate(events) if e[0] == "replace" and e[2] == str(destination))
    source = events[commit][1]
    before = {e[1] for e in events[:commit] if e[0] == "fsync"}
    missing = [str(p) for p in written if str(p) not in before]
    assert not missing, f"not fsynced before {source} became {destination}: {missing}"
    assert ("fsync", str(destination.parent)) in events[commit + 1 :], (
        f"{destination.parent} not fsynced after the rename"
    )


def test_every_save_fsyncs_its_bytes_before_the_commit_and_the_folder_after(tmp_path, synced):
    path = tmp_path / "labels"
    buffer = PreferenceBuffer(CAPACITY, path=path)
    buffer.extend(make_queries(2))  # the first save: a folder built beside PATH, renamed onto it
    tmp = Path(next(e[1] for e in synced if e[0] == "replace"))
    assert_committed_durably(synced, path, [tmp / "labels-00000001.pt", tmp / "preference_buffer.json", tmp])
    synced.clear()
    buffer.extend(make_queries(2, seed=1))  # in place: the next data file, then the index replaced
    assert_committed_durably(
        synced, path / "preference_buffer.json", [path / "labels-00000002.pt", path / ".preference_buffer.json.tmp"]
    )

    synced.clear()
    replay = make_replay_buffer(CFG)
    replay.extend(transitions(10, 0))
    Checkpointer(tmp_path / "run").save({"step": 10}, Part(), Part(), None, replay)
    folder = next((tmp_path / "run" / "replay_buffer").iterdir())
    assert_committed_durably(
        synced,
        tmp_path / "run" / "checkpoint.pt",
        [tmp_path / "run" / ".checkpoint.pt.tmp", folder.parent, *sorted(folder.rglob("*"))],
    )


def test_dumps_fsyncs_its_bytes_before_the_commit_and_the_folder_after(tmp_path, synced):
    buffer = PreferenceBuffer(CAPACITY)
    buffer.extend(make_queries(2))
    buffer.dumps(tmp_path / "copy")  # a new folder, built beside it and renamed onto it
    tmp = Path(next(e[1] for e in synced if e[0] == "replace"))
    assert_committed_durably(
        synced, tmp_path / "copy", [tmp / "labels-00000001.pt", tmp / "preference_buffer.json", tmp]
    )
    synced.clear()
    buffer.dumps(tmp_path / "copy")  # over the store: the next data file, then the index replaced
    assert_committed_durably(
        synced,
        tmp_path / "copy" / "preference_buffer.json",
        [tmp_path / "copy" / "labels-00000002.pt", tmp_path / "copy" / ".preference_buffer.json.tmp"],
    )


def test_consume_marks_what_the_buffer_already_holds_without_storing_it_again(tmp_path):
    # The state a kill between the buffer's save and the queue's commit leaves, made by hand: the
    # buffer holds the first two labels with their ids, the queue has not marked them consumed.
    queries = pending(3, 0)
    queue = QueryQueue(tmp_path)
    qids = queue.publish(queries)
    for qid in qids:
        queue.add_label(qid, "right", labeller="x")
    stored = queries[:2].clone()
    for seg in ("segment_0", "segment_1"):
        stored[seg, "explanation"] = torch.zeros(2, 6, dtype=torch.bool)
    stored["preference"], stored["annotated"] = torch.ones(2), torch.zeros(2, dtype=torch.bool)
    buffer = PreferenceBuffer(CAPACITY, path=tmp_path / "preferences")
    buffer.extend(stored, query_ids=qids[:2])
    got = queue.consume(buffer=buffer)
    assert buffer.query_ids == qids and len(got) == 1  # only the third is stored now, and returned
    assert torch.equal(got["segment_0", "observation"][0], queries["segment_0", "observation"][2])
    assert queue.counts()["consumed"] == 3
    assert (
        queue.consume(buffer=buffer).shape == (0,)
        and len(PreferenceBuffer(CAPACITY, path=tmp_path / "preferences")) == 3
    )
