"""The folder a :class:`~torchrl_annopref.PreferenceBuffer` is stored in: writing it, and reading and checking
formats 1 and 2 (docs/label_store.md describes the files, their checksums and what a crash at any point leaves)."""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import shutil
import uuid
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_annopref.data._validation import CANONICAL, validated
from torchrl_annopref.data.durable import atomic_write, fsync_folder, write_file

_FORMAT_VERSION = 2
META_FILE = "preference_buffer.json"
_DATA_RE = re.compile(r"^labels-(\d{8})\.pt$")
_V1_DIR = "replay_buffer"  # format 1 kept TorchRL's ReplayBuffer.dumps() layout here
_META_KEYS = {  # format 2's index: key -> allowed types
    "format": (int,),
    "capacity": (int,),
    "length": (int,),
    "schema": (dict, type(None)),
    "data": (str, type(None)),
    "data_bytes": (int,),
    "data_sha256": (str, type(None)),
    "meta_sha256": (str,),
}
_SCHEMA_KEYS = {"segment_length": int, "observation_dim": int, "action_dim": int, "env_reward": bool}


class PreferenceStoreError(ValueError):
    """A stored PreferenceBuffer that cannot be read as it was written: a missing, damaged or
    unknown file. The message names the file and what is wrong; nothing in the store is changed."""


def read_stored(path: str | os.PathLike) -> tuple[int, dict | None, TensorDictBase | None, list]:
    """The store at ``path`` as :func:`read_store` reads it; a missing one is an error."""
    stored = read_store(Path(path))
    if stored is None:
        raise FileNotFoundError(f"no PreferenceBuffer at {path} (no {META_FILE}).")
    return stored


# -- the stored folder (docs/label_store.md) -----------------------------------------------
# Format 2: PATH/preference_buffer.json (the index: capacity, schema, length, the data file's
# name, size and sha256, and its own sha256) and PATH/labels-NNNNNNNN.pt (the rows and their
# query ids, one torch.save'd dict). A save writes the next data file, then replaces the index:
# that rename is the commit. The first save builds the folder beside PATH and renames it in.
def write_store(path: Path, capacity: int, schema: dict | None, rows: TensorDictBase | None, query_ids: list) -> None:
    path = Path(os.path.abspath(path))
    in_place = (path / META_FILE).exists()
    if not in_place and path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise ValueError(
            f"{path} exists and holds no PreferenceBuffer ({META_FILE} is missing): "
            "refusing to write over it; give another path."
        )
    blob, name = b"", None
    if rows is not None:
        buffer = io.BytesIO()
        tensors = {"/".join(_as_tuple(k)): v.contiguous() for k, v in rows.items(True, True)}
        torch.save({"tensors": tensors, "query_ids": query_ids}, buffer)
        blob = buffer.getvalue()
        generations = [int(m[1]) for m in map(_DATA_RE.match, os.listdir(path) if in_place else []) if m]
        name = f"labels-{max(generations, default=0) + 1:08d}.pt"
    meta = {
        "format": _FORMAT_VERSION,
        "capacity": capacity,
        "length": len(query_ids),
        "schema": schema,
        "data": name,
        "data_bytes": len(blob),
        "data_sha256": hashlib.sha256(blob).hexdigest() if name else None,
    }
    meta["meta_sha256"] = _meta_digest(meta)
    meta_bytes = json.dumps(meta, indent=1).encode()
    if in_place:
        if name is not None:
            write_file(path / name, blob)  # fsynced: the index never names bytes that are not on disk
        atomic_write(path / META_FILE, meta_bytes)  # the commit
        for entry in os.listdir(path):  # the copy it replaced, and a format-1 store it upgraded
            if _DATA_RE.match(entry) and entry != name:
                os.unlink(path / entry)
            elif entry == _V1_DIR:
                shutil.rmtree(path / entry)
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:12]}")
        tmp.mkdir()  # with the user's umask, unlike mkdtemp's private 0700
        if name is not None:
            write_file(tmp / name, blob)
        write_file(tmp / META_FILE, meta_bytes)
        fsync_folder(tmp)
        os.replace(tmp, path)  # the commit: PATH appears complete (an empty folder there is replaced)
        fsync_folder(path.parent)
    _remove_leftovers_beside(path)


def _remove_leftovers_beside(path: Path) -> None:
    """Removes what crashed saves left beside ``path``: first-save folders (``.NAME.tmp-*``) and format 1's
    copies (``.NAME.old``, ``.NAME.XXXXXXXX``); only called once a complete copy is committed at ``path``."""
    leftover = re.compile(rf"^\.{re.escape(path.name)}\.(old|tmp-[0-9a-f]{{12}}|[a-z0-9_]{{8}})$")
    for entry in os.listdir(path.parent):
        if leftover.match(entry):
            shutil.rmtree(path.parent / entry, ignore_errors=True)


def read_store(path: Path) -> tuple[int, dict | None, TensorDictBase | None, list] | None:
    """``(capacity, schema, rows, query_ids)`` of the store at ``path``, checked; ``None`` if nothing is stored."""
    path = Path(os.path.abspath(path))
    folder = path
    if not (path / META_FILE).exists():
        if not path.exists():
            folder = path.with_name(f".{path.name}.old")  # format 1, killed between its two renames
            if not (folder / META_FILE).exists():
                return None
        elif not path.is_dir():
            raise _damaged(path, "is a file, not a PreferenceBuffer folder")
        elif any(path.iterdir()):
            raise _damaged(
                path / META_FILE,
                f"is missing, but {path} holds {sorted(os.listdir(path))[:5]}: the store's index is gone",
            )
        else:
            return None  # an empty folder: nothing stored yet
    meta = _read_meta(folder / META_FILE)
    rows, query_ids = (_read_v1 if meta["format"] == 1 else _read_v2)(folder, meta)
    return meta["capacity"], meta["schema"], rows, query_ids


def _read_meta(file: Path) -> dict:
    try:
        meta = json.loads(file.read_bytes())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _damaged(file, f"is not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise _damaged(file, f"holds a JSON {type(meta).__name__}, not an object")
    version = meta.get("format")
    if version not in (1, 2) or isinstance(version, bool):
        raise _damaged(
            file,
            f"has format {version!r}; this version of torchrl-annopref reads formats 1 and 2 "
            "(was it written by a newer one?)",
        )
    if version == 2:
        if meta.get("meta_sha256") != _meta_digest(meta):
            raise _damaged(file, "does not match its own sha256 (meta_sha256): it was changed after it was written")
        keys = _META_KEYS
    else:
        keys = {k: _META_KEYS[k] for k in ("format", "capacity", "length", "schema")}
    for key, types in keys.items():
        if key not in meta:
            raise _damaged(file, f"lacks {key!r}")
        if not isinstance(meta[key], types) or isinstance(meta[key], bool):
            raise _damaged(file, f"has {key}={meta[key]!r}, expected {' or '.join(t.__name__ for t in types)}")
    capacity, length, schema = meta["capacity"], meta["length"], meta["schema"]
    if capacity < 1 or not 0 <= length <= capacity:
        raise _damaged(file, f"records length {length} and capacity {capacity}")
    if (schema is None) != (length == 0):
        raise _damaged(file, f"records {length} rows but {'no' if schema is None else 'a'} schema")
    if schema is not None and (
        set(schema) != set(_SCHEMA_KEYS)
        or not all(type(schema[k]) is t and (t is bool or schema[k] > 0) for k, t in _SCHEMA_KEYS.items())
    ):
        raise _damaged(
            file,
            f"has the schema {schema}, expected positive ints "
            f"{sorted(k for k, t in _SCHEMA_KEYS.items() if t is int)} and a bool env_reward",
        )
    data = meta.get("data")
    if version == 2 and ((data is None) != (length == 0) or (data is not None and not _DATA_RE.match(data))):
        raise _damaged(file, f"names the data file {data!r} for {length} rows")
    return meta


def _read_v2(folder: Path, meta: dict) -> tuple[TensorDictBase | None, list]:
    if meta["length"] == 0:
        return None, []
    file = folder / meta["data"]
    try:
        blob = file.read_bytes()
    except FileNotFoundError:
        raise _damaged(file, f"is missing ({META_FILE} names it)") from None
    if len(blob) != meta["data_bytes"]:
        raise _damaged(
            file, f"is {len(blob)} bytes, {META_FILE} records {meta['data_bytes']} (truncated or overwritten)"
        )
    if hashlib.sha256(blob).hexdigest() != meta["data_sha256"]:
        raise _damaged(file, f"does not match the sha256 in {META_FILE}: its bytes changed after it was written")
    try:
        content = torch.load(io.BytesIO(blob), weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same damage
        raise _damaged(file, f"cannot be read by torch.load ({type(e).__name__})") from None
    if (
        not isinstance(content, dict)
        or set(content) != {"tensors", "query_ids"}
        or not isinstance(content["tensors"], dict)
    ):
        raise _damaged(file, "is not a PreferenceBuffer data file (expected a dict of 'tensors' and 'query_ids')")
    query_ids = content["query_ids"]
    if (
        not isinstance(query_ids, list)
        or len(query_ids) != meta["length"]
        or not all(i is None or (isinstance(i, str) and i) for i in query_ids)
    ):
        raise _damaged(file, f"holds query ids that are not {meta['length']} strings or None")
    named = [i for i in query_ids if i is not None]
    if len(set(named)) != len(named):
        raise _damaged(file, "holds a query id twice")
    return _checked_rows(file, content["tensors"], meta), query_ids


def _read_v1(folder: Path, meta: dict) -> tuple[TensorDictBase | None, list]:
    """Format 1 (TorchRL's ReplayBuffer.dumps() layout) has no checksums: file sizes and values are checked."""
    if meta["length"] == 0:
        return None, []
    storage = folder / _V1_DIR / "storage"
    for meta_file in sorted(storage.rglob("meta.json")):  # a short memmap file would load as zeros
        try:
            entries = json.loads(meta_file.read_bytes())
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise _damaged(meta_file, f"is not valid JSON ({e})") from None
        for key, spec in entries.items():
            if isinstance(spec, dict) and "shape" in spec:
                file = meta_file.parent / f"{key}.memmap"
                dtype = getattr(torch, str(spec.get("dtype")).removeprefix("torch."), None)
                if not isinstance(dtype, torch.dtype):
                    raise _damaged(meta_file, f"gives {key!r} the dtype {spec.get('dtype')!r}")
                expected = math.prod(spec["shape"]) * dtype.itemsize
                size = file.stat().st_size if file.exists() else None
                if size != expected:
                    raise _damaged(
                        file,
                        "is missing"
                        if size is None
                        else f"is {size} bytes, expected {expected} ({dtype} {spec['shape']}): truncated",
                    )
    try:
        stored = TensorDict.load_memmap(storage)
    except Exception as e:  # noqa: BLE001
        raise _damaged(storage, f"cannot be read ({type(e).__name__}: {e})") from None
    if stored.batch_dims != 1 or stored.shape[0] < meta["length"]:
        raise _damaged(storage, f"holds {tuple(stored.shape)} rows, {META_FILE} records {meta['length']}")
    tensors = {"/".join(_as_tuple(k)): v.clone() for k, v in stored[: meta["length"]].items(True, True)}
    return _checked_rows(storage, tensors, meta), [None] * meta["length"]


def _checked_rows(file: Path, tensors: dict, meta: dict) -> TensorDictBase:
    """The stored rows as a TensorDict, refused unless exactly what :meth:`PreferenceBuffer.extend` would store."""
    schema, n = meta["schema"], meta["length"]
    expected = {"preference": torch.float32, "annotated": torch.bool}
    for seg in CANONICAL.segments:
        expected.update(
            {f"{seg}/observation": torch.float32, f"{seg}/action": torch.float32, f"{seg}/explanation": torch.bool}
        )
        if schema["env_reward"]:
            expected[f"{seg}/env_reward"] = torch.float32
    if set(tensors) != set(expected):
        raise _damaged(file, f"holds the entries {sorted(tensors)}, expected {sorted(expected)}")
    rows = TensorDict({}, batch_size=[n])
    for key, dtype in expected.items():
        value = tensors[key]
        if not isinstance(value, torch.Tensor) or value.dtype != dtype:
            raise _damaged(file, f"holds {key!r} as {getattr(value, 'dtype', type(value).__name__)}, expected {dtype}")
        if value.ndim == 0 or value.shape[0] != n:
            raise _damaged(file, f"holds {key!r} with shape {tuple(value.shape)}, but {META_FILE} records {n} rows")
        rows.set(tuple(key.split("/")), value)
    try:
        rows, _ = validated(rows, schema, CANONICAL)
    except (ValueError, KeyError, TypeError) as e:
        raise _damaged(file, f"holds values a PreferenceBuffer refuses: {e}") from None
    return rows


def _damaged(file: Path, problem: str) -> PreferenceStoreError:
    return PreferenceStoreError(
        f"{file} {problem.rstrip('.')}. The PreferenceBuffer was not loaded and nothing was changed: "
        "restore the file, or move the folder away to start a new store."
    )


def _meta_digest(meta: dict) -> str:
    content = {k: v for k, v in meta.items() if k != "meta_sha256"}
    return hashlib.sha256(json.dumps(content, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _as_tuple(key) -> tuple:
    return key if isinstance(key, tuple) else (key,)
