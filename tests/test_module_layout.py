"""The library's, the recipes' and the benchmarks' files stay of one job each: none over 500 lines, no function
over 60 lines (its docstring not counted), and the names that moved to private modules are still importable from
their old homes."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHECKED = [ROOT / "torchrl_annopref", ROOT / "recipes", ROOT / "benchmarks"]
MAX_FILE_LINES, MAX_FUNCTION_LINES = 500, 60


def function_lengths(source: str):
    """``(qualified name, lines)`` of every function in ``source``: from its ``def`` to its last line, less its
    docstring."""
    tree = ast.parse(source)
    out = []

    def visit(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef):
                    lines = child.end_lineno - child.lineno + 1
                    first = child.body[0]
                    if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                        lines -= first.end_lineno - first.lineno + 1
                    out.append((name, lines))
                visit(child, name + ".")
            else:
                visit(child, prefix)

    visit(tree, "")
    return out


def test_function_lengths_are_measured():
    source = (
        'def f(x):\n    """Doc\n    string."""\n    y = x\n    return y\n\n\nclass C:\n    def g(self):\n        pass\n'
    )
    assert function_lengths(source) == [("f", 3), ("C.g", 2)]


@pytest.mark.parametrize("package", CHECKED, ids=lambda path: path.name)
def test_no_file_over_500_lines_and_no_function_over_60(package):
    long_files, long_functions = [], []
    for path in sorted(package.rglob("*.py")):
        source = path.read_text(encoding="utf-8")
        relative = path.relative_to(ROOT).as_posix()
        if len(source.splitlines()) > MAX_FILE_LINES:
            long_files.append(f"{relative}: {len(source.splitlines())} lines")
        for name, lines in function_lengths(source):
            if lines > MAX_FUNCTION_LINES:
                long_functions.append(f"{relative}:{name}: {lines} lines")
    assert not long_files, f"split these files by job (at most {MAX_FILE_LINES} lines): {long_files}"
    assert not long_functions, f"break these up into named steps (at most {MAX_FUNCTION_LINES} lines): {long_functions}"


MOVED = {  # old home -> names defined there before the split, now defined in a private module
    "torchrl_annopref.data.preference_buffer": ["PreferenceBuffer", "PreferenceStoreError"],
    "torchrl_annopref.data": ["PreferenceBuffer", "PreferenceStoreError"],
    "torchrl_annopref.human.app": [
        "create_app",
        "LabelIn",
        "ApiError",
        "server_config",
        "run_server",
        "RateLimitFilter",
        "LOCAL_HOSTS",
        "SECURITY_HEADERS",
    ],
    "torchrl_annopref.human.queue": [
        "QueryQueue",
        "Label",
        "QueryConflict",
        "QueryClosed",
        "QUERY_ID_RE",
        "CHOICES",
        "parse_preference",
        "HUMAN_DIR",
        "DB_FILE",
        "SEGMENTS",
        "PROPOSAL",
    ],
}


@pytest.mark.parametrize("module", sorted(MOVED))
def test_moved_names_are_importable_from_their_old_homes(module):
    if module.startswith("torchrl_annopref.human.app"):
        pytest.importorskip("fastapi")
    imported = importlib.import_module(module)
    assert [name for name in MOVED[module] if not hasattr(imported, name)] == []


def test_the_old_and_new_homes_hold_the_same_objects():
    pytest.importorskip("fastapi")
    from torchrl_annopref.data import _store, preference_buffer
    from torchrl_annopref.human import _queue_answers, _queue_db, _server, app, queue

    assert preference_buffer.PreferenceStoreError is _store.PreferenceStoreError
    assert app.server_config is _server.server_config and app.RateLimitFilter is _server.RateLimitFilter
    assert queue.Label is _queue_answers.Label and queue.QUERY_ID_RE is _queue_db.QUERY_ID_RE
