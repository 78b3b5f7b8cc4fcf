"""Writing files so that a crash or a power cut leaves either the old or the new content.

``os.replace`` is atomic with respect to other processes and to a killed writer, but the
kernel may persist the rename before the renamed file's bytes, and a new directory entry is
only durable once its directory is fsynced. So every commit here is: write, fsync the file,
rename, fsync the folder. The label store (:class:`~torchrl_annopref.PreferenceBuffer`) and
the recipe's checkpoints write through these functions (docs/label_store.md).
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["atomic_write", "fsync_folder", "fsync_tree", "write_file"]


def write_file(path: str | os.PathLike, data: bytes | memoryview) -> None:
    """Writes ``data`` to ``path`` (created or truncated) and fsyncs it before returning.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_annopref.data.durable import write_file
        >>> path = Path(tempfile.mkdtemp()) / "a.bin"
        >>> write_file(path, b"labels")
        >>> path.read_bytes()
        b'labels'
    """
    data = memoryview(data).cast("B")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
    try:
        written = 0
        while written < len(data):
            written += os.write(fd, data[written:])
        os.fsync(fd)  # the bytes are on disk before anything (a rename, an index) points at them
    finally:
        os.close(fd)


def _fsync(path: str | os.PathLike, flags: int = os.O_RDONLY) -> None:
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_folder(path: str | os.PathLike) -> None:
    """fsyncs the folder ``path``, which makes its entries (new files, renames, removals) durable."""
    _fsync(path, os.O_RDONLY | os.O_DIRECTORY)


def fsync_tree(path: str | os.PathLike) -> None:
    """fsyncs every file and folder under ``path`` (and ``path``): for a folder another library wrote."""
    for folder, _, files in os.walk(os.fspath(path), topdown=False):
        for name in files:
            _fsync(os.path.join(folder, name))
        fsync_folder(folder)


def atomic_write(path: str | os.PathLike, data: bytes | memoryview) -> None:
    """Replaces the file ``path`` by ``data`` atomically and durably.

    The data goes to ``.NAME.tmp`` beside it first (fsynced), which is then renamed over
    ``path`` and the folder fsynced: a reader, or the next run after a crash at any point,
    finds either the complete old file or the complete new one. A ``.NAME.tmp`` left by a
    crash is overwritten by the next write.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_annopref.data.durable import atomic_write
        >>> path = Path(tempfile.mkdtemp()) / "index.json"
        >>> atomic_write(path, b'{"length": 3}')
        >>> atomic_write(path, b'{"length": 5}')
        >>> path.read_text(), sorted(p.name for p in path.parent.iterdir())
        ('{"length": 5}', ['index.json'])
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    write_file(tmp, data)
    os.replace(tmp, path)
    fsync_folder(path.parent)  # the rename itself survives a power cut before this returns
