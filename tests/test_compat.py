"""torchrl_annopref._compat: the private members of TorchRL and uvicorn work with the installed versions, and
a changed library (another version, a member gone) is refused with a message naming it and the fix."""

from __future__ import annotations

import asyncio
import re
import sys
import threading
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_annopref import AnnotatedPreferenceLoss, PreferenceKeys, RewardModelEnsemble, _compat
from torchrl_annopref._compat import CompatibilityError

ROOT = Path(__file__).resolve().parents[1]


def test_the_tested_ranges_are_pyproject_pins():
    if sys.version_info < (3, 11):
        pytest.skip("tomllib is Python 3.11+")
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requirements = project["dependencies"] + [r for extra in project["optional-dependencies"].values() for r in extra]
    pins = {m[1]: m[2] for r in requirements if (m := re.fullmatch(r"([a-z][a-z0-9-]*)(\S+)", r.replace(" ", "")))}
    assert {name: pins[name] for name in _compat.TESTED} == _compat.TESTED


@pytest.mark.parametrize(
    ("version", "spec", "inside"),
    [
        ("0.14.1", ">=0.14.1,<0.15", True),
        ("0.14.9+cpu", ">=0.14.1,<0.15", True),
        ("0.14.0", ">=0.14.1,<0.15", False),
        ("0.15.0", ">=0.14.1,<0.15", False),
        ("0.15.0.dev3", ">=0.14.1,<0.15", False),
        ("0.30.0", ">=0.30,<1", True),
        ("0.29.9", ">=0.30,<1", False),
        ("1.0", ">=0.30,<1", False),
    ],
)
def test_version_ranges(version, spec, inside):
    assert _compat._in_range(version, spec) is inside


# -- the installed versions ------------------------------------------------------------------------
def test_the_installed_versions_are_in_the_tested_ranges():
    import torchrl
    import uvicorn

    assert _compat.check_version("torchrl", "x") == torchrl.__version__
    assert _compat.check_version("uvicorn", "x") == uvicorn.__version__


def test_a_prefetching_buffers_queue_is_dropped():
    rb = ReplayBuffer(storage=LazyTensorStorage(16), batch_size=4, prefetch=3)
    rb.extend(TensorDict({"x": torch.arange(16.0)}, [16]))
    rb.sample()  # queues the next batches
    assert len(rb._prefetch_queue) > 0
    lock = _compat.futures_lock(rb)
    assert lock is rb._futures_lock
    with lock:
        _compat.clear_prefetch_queue(rb)
        assert len(rb._prefetch_queue) == 0
        other = []
        thread = threading.Thread(target=lambda: other.append(lock.acquire(blocking=False)))
        thread.start()
        thread.join()
        assert other == [False]  # held: no prefetch can be queued meanwhile
    assert rb.sample().shape == (4,)  # and it samples (and prefetches) again


def test_a_losss_accepted_key_names():
    loss = AnnotatedPreferenceLoss(RewardModelEnsemble(3, 1, num_members=2, num_cells=8, seed=0))
    names = _compat.accepted_key_names(loss)
    assert names == ("segment_0", "segment_1", "observation", "action", "explanation", "annotated", "preference")
    assert all(hasattr(loss.tensor_keys, name) and hasattr(PreferenceKeys(), name) for name in names)


def test_uvicorns_h11_protocol_and_its_members():
    import h11
    import uvicorn
    from uvicorn.protocols.http.h11_impl import H11Protocol
    from uvicorn.server import ServerState

    assert _compat.uvicorn_h11_protocol() is H11Protocol

    async def app(scope, receive, send):
        pass

    loop = asyncio.new_event_loop()
    try:
        state = ServerState()
        protocol = H11Protocol(uvicorn.Config(app, log_level="warning"), state, {}, _loop=loop)
        assert _compat.open_connections(protocol) is state.connections
        assert _compat.awaiting_request(protocol) and not _compat.request_received(protocol)
        protocol.conn.receive_data(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
        assert isinstance(protocol.conn.next_event(), h11.Request)
        assert not _compat.awaiting_request(protocol)
        assert isinstance(protocol.conn.next_event(), h11.EndOfMessage)
        assert _compat.request_received(protocol)
    finally:
        loop.close()


# -- a changed library -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("distribution", "found", "call"),
    [
        ("torchrl", "0.15.0", lambda: _compat.futures_lock(ReplayBuffer(storage=LazyTensorStorage(4)))),
        ("torchrl", "0.13.2", lambda: _compat.accepted_key_names(object())),
        ("uvicorn", "1.0.0", _compat.uvicorn_h11_protocol),
    ],
)
def test_an_untested_version_is_refused_naming_it_and_the_fix(monkeypatch, distribution, found, call):
    monkeypatch.setattr(_compat, "_installed_version", lambda name: found if name == distribution else "0")
    spec = _compat.TESTED[distribution]
    with pytest.raises(CompatibilityError) as error:
        call()
    message = str(error.value)
    assert message.startswith(f"{distribution} {found} is installed, but torchrl-annopref uses ")
    assert f"tested with {distribution}{spec} only; install a tested version (pip install '{distribution}{spec}')." in (
        message
    )


def test_a_replay_buffer_without_its_private_members_is_refused(monkeypatch):
    import torchrl

    rb = ReplayBuffer(storage=LazyTensorStorage(4))
    del rb._futures_lock
    with pytest.raises(CompatibilityError) as error:
        _compat.futures_lock(rb)
    assert str(error.value) == (
        f"torchrl {torchrl.__version__} has changed: ReplayBuffer lacks _futures_lock, which torchrl-annopref uses "
        "for dropping a prefetching replay buffer's queue of batches (tested with torchrl>=0.14.1,<0.15); install a "
        "tested version (pip install 'torchrl>=0.14.1,<0.15')."
    )
    monkeypatch.delattr(ReplayBuffer, "_clear_prefetch_queue_locked")
    with pytest.raises(CompatibilityError, match=r"ReplayBuffer lacks _futures_lock, _clear_prefetch_queue_locked,"):
        _compat.clear_prefetch_queue(rb)


def test_a_loss_without_accepted_keys_is_refused():
    with pytest.raises(CompatibilityError, match=r"has changed: object lacks an _AcceptedKeys dataclass, which "):
        _compat.accepted_key_names(object())


def test_an_h11_protocol_without_its_members_is_refused(monkeypatch):
    from uvicorn.protocols.http.h11_impl import H11Protocol

    from torchrl_annopref.human.app import server_config

    monkeypatch.delattr(H11Protocol, "on_response_complete")
    with pytest.raises(CompatibilityError, match=r"H11Protocol lacks on_response_complete\(\), which torchrl-annopref"):
        _compat.uvicorn_h11_protocol()

    def init_without_connections(self, config, server_state, app_state, _loop=None):
        self.conn = None

    monkeypatch.undo()
    monkeypatch.setattr(H11Protocol, "__init__", init_without_connections)
    with pytest.raises(CompatibilityError, match=r"H11Protocol lacks the attribute 'connections', which ") as error:
        server_config(object(), port=0)  # the server refuses it before serving
    assert "the labelling app's bounds on connections" in str(error.value)
    assert "pip install 'uvicorn>=0.30,<1'" in str(error.value)


def test_a_dm_control_envs_wrapped_env():
    pytest.importorskip("dm_control")
    from torchrl.envs import DMControlEnv

    env = DMControlEnv("cartpole", "balance")
    assert _compat.wrapped_env(env) is env._env and hasattr(_compat.wrapped_env(env), "physics")
    assert _compat.wrapped_env(object()) is None
    del env._env
    with pytest.raises(CompatibilityError, match=r"DMControlEnv lacks _env, which torchrl-annopref uses for reading"):
        _compat.wrapped_env(env)
