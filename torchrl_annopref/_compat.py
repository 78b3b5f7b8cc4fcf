"""Every use of another library's private members, and the check that they are still there.

torchrl-annopref reaches past three libraries' public APIs, each for a job they expose no call for:

- TorchRL's :class:`~torchrl.data.ReplayBuffer`: ``_futures_lock`` and ``_clear_prefetch_queue_locked()``,
  to drop the batches a ``prefetch=k`` buffer sampled before its rows were relabelled
  (:func:`futures_lock`, :func:`clear_prefetch_queue`; TorchRL's own ``load_state_dict`` does the same);
- TorchRL's :class:`~torchrl.envs.DMControlEnv`: ``_env``, the dm_control environment it wraps, whose physics
  the labelling app replays (:func:`wrapped_env`);
- TorchRL's loss convention: the names a :class:`~torchrl.objectives.LossModule` accepts in
  ``set_keys`` are the fields of its ``_AcceptedKeys`` dataclass (:func:`accepted_key_names`);
- uvicorn's h11 protocol, ``uvicorn.protocols.http.h11_impl.H11Protocol``, which the labelling
  app's server subclasses to bound its connections (:func:`uvicorn_h11_protocol`): its
  ``on_response_complete`` hook and, on an instance, the server's set of open ``connections``
  (:func:`open_connections`) and the h11 connection ``conn`` (:func:`awaiting_request`,
  :func:`request_received`).

Each helper first checks the installed version against the range tested (pyproject.toml's pins,
:data:`TESTED`) and that the members are there, and otherwise raises :class:`CompatibilityError`
naming the library, the version found, what is missing and the fix. The three readers of a
connection's members, called for every request, rely on :func:`uvicorn_h11_protocol`'s check, made
once when the server is configured.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.metadata
import re
from typing import Any

__all__ = [
    "TESTED",
    "CompatibilityError",
    "accepted_key_names",
    "check_version",
    "clear_prefetch_queue",
    "futures_lock",
    "awaiting_request",
    "open_connections",
    "request_received",
    "uvicorn_h11_protocol",
    "wrapped_env",
]

#: The versions each library's private members were tested with: pyproject.toml's pins
#: (tests/test_compat.py checks that the two agree).
TESTED = {"torchrl": ">=0.14.1,<0.15", "uvicorn": ">=0.30,<1"}

# Members of uvicorn's H11Protocol used by the labelling app's server: methods of the class, and
# attributes its __init__ sets on an instance.
_H11_METHODS = ("connection_made", "data_received", "connection_lost", "on_response_complete")
_H11_ATTRIBUTES = ("connections", "conn")


class CompatibilityError(RuntimeError):
    """An installed library lacks a private member torchrl-annopref uses, or is of an untested version."""


@functools.lru_cache
def _installed_version(distribution: str) -> str:
    return importlib.metadata.version(distribution)  # read once: some helpers are called at every env step


def _release(version: str) -> tuple[int, ...]:
    """The leading release numbers of ``version`` ("0.14.1+cpu" -> (0, 14, 1))."""
    match = re.match(r"\d+(\.\d+)*", version)
    return tuple(int(part) for part in match.group(0).split(".")) if match else ()


def _in_range(version: str, spec: str) -> bool:
    """Whether ``version`` satisfies ``spec``, a comma-separated list of ``>=X`` and ``<Y`` bounds."""
    found = _release(version)
    for bound in spec.split(","):
        operator, limit = re.match(r"(>=|<)(.+)", bound.strip()).groups()  # type: ignore[union-attr]
        if (found >= _release(limit)) != (operator == ">="):
            return False
    return True


def _fix(distribution: str) -> str:
    return f"install a tested version (pip install '{distribution}{TESTED[distribution]}')"


def check_version(distribution: str, uses: str) -> str:
    """The installed version of ``distribution`` (a key of :data:`TESTED`), refused outside the range tested.

    ``uses`` says what torchrl-annopref uses it for, for the message."""
    version = _installed_version(distribution)
    if not _in_range(version, TESTED[distribution]):
        raise CompatibilityError(
            f"{distribution} {version} is installed, but torchrl-annopref uses {uses}, private to "
            f"{distribution}, and was tested with {distribution}{TESTED[distribution]} only; {_fix(distribution)}."
        )
    return version


def _missing(distribution: str, version: str, owner: str, missing: list[str], uses: str) -> CompatibilityError:
    return CompatibilityError(
        f"{distribution} {version} has changed: {owner} lacks {', '.join(missing)}, which torchrl-annopref "
        f"uses for {uses} (tested with {distribution}{TESTED[distribution]}); {_fix(distribution)}."
    )


# -- TorchRL ---------------------------------------------------------------------------------------
_PREFETCH = "dropping a prefetching replay buffer's queue of batches"


def _prefetch_members(replay_buffer) -> None:
    version = check_version("torchrl", "ReplayBuffer._futures_lock and _clear_prefetch_queue_locked()")
    missing = [
        name
        for name in ("_futures_lock", "_clear_prefetch_queue_locked")
        if not hasattr(replay_buffer, name)  # _futures_lock is set by ReplayBuffer.__init__
    ]
    if missing:
        raise _missing("torchrl", version, type(replay_buffer).__name__, missing, _PREFETCH)


def futures_lock(replay_buffer) -> Any:
    """The lock under which ``replay_buffer`` (a TorchRL ``ReplayBuffer``) queues its prefetched batches;
    holding it keeps :meth:`~torchrl.data.ReplayBuffer.sample` from prefetching."""
    _prefetch_members(replay_buffer)
    return replay_buffer._futures_lock


def clear_prefetch_queue(replay_buffer) -> None:
    """Cancels and drops the batches ``replay_buffer`` prefetched; call it holding :func:`futures_lock`."""
    _prefetch_members(replay_buffer)
    replay_buffer._clear_prefetch_queue_locked()


def accepted_key_names(loss) -> tuple[str, ...]:
    """The names ``loss.set_keys`` accepts: the fields of its ``_AcceptedKeys`` dataclass, TorchRL's
    :class:`~torchrl.objectives.LossModule` convention (each name is an attribute of ``loss.tensor_keys``)."""
    version = check_version("torchrl", "a loss's _AcceptedKeys dataclass")
    accepted = getattr(loss, "_AcceptedKeys", None)
    if accepted is None or not dataclasses.is_dataclass(accepted):
        raise _missing(
            "torchrl",
            version,
            type(loss).__name__,
            ["an _AcceptedKeys dataclass"],
            "reading the tensordict keys its set_keys accepts",
        )
    return tuple(field.name for field in dataclasses.fields(accepted))


def wrapped_env(env) -> Any:
    """The environment a TorchRL env wrapper wraps (its ``_env``: dm_control's for a
    :class:`~torchrl.envs.DMControlEnv`), None for an env that wraps none."""
    from torchrl.envs import DMControlWrapper

    if isinstance(env, DMControlWrapper):
        version = check_version("torchrl", "DMControlEnv._env")
        if not hasattr(env, "_env"):
            raise _missing("torchrl", version, type(env).__name__, ["_env"], "reading its dm_control physics")
    return getattr(env, "_env", None)


# -- uvicorn ---------------------------------------------------------------------------------------
_SERVER = "the labelling app's bounds on connections (request deadline, connection cap, head size)"


def uvicorn_h11_protocol() -> type:
    """uvicorn's h11 protocol class (``uvicorn.protocols.http.h11_impl.H11Protocol``), checked to have the
    members the labelling app's server uses: the methods it overrides and the instance attributes
    :func:`open_connections`, :func:`awaiting_request` and :func:`request_received` read."""
    version = check_version("uvicorn", "its h11 protocol class, H11Protocol")
    try:
        from uvicorn.protocols.http.h11_impl import H11Protocol
    except ImportError:
        raise _missing("uvicorn", version, "uvicorn.protocols.http.h11_impl", ["H11Protocol"], _SERVER) from None
    code = getattr(H11Protocol.__init__, "__code__", None)
    init_names = set(code.co_names) if code is not None else set()  # the attributes __init__ sets, among others
    missing = [f"{name}()" for name in _H11_METHODS if not callable(getattr(H11Protocol, name, None))]
    missing += [f"the attribute {name!r}" for name in _H11_ATTRIBUTES if name not in init_names]
    if missing:
        raise _missing("uvicorn", version, "H11Protocol", missing, _SERVER)
    return H11Protocol


def open_connections(protocol) -> set:
    """The set of the server's open connections (protocols) that uvicorn shares between them."""
    return protocol.connections


def awaiting_request(protocol) -> bool:
    """Whether the client of ``protocol``'s connection is to send a request and has sent none of it yet."""
    import h11

    return protocol.conn.their_state is h11.IDLE


def request_received(protocol) -> bool:
    """Whether the client of ``protocol``'s connection has sent the whole of its current request."""
    import h11

    return protocol.conn.their_state is h11.DONE
