"""The documentation cannot drift: every Python example runs, and no file points outside the repository.

- Every fenced ```python block of README.md and docs/**/*.md is executed, each file's blocks in
  order in one namespace (a later block may use names from an earlier one of the same file), in a
  fresh temporary working directory. Other blocks (```bash, plain ```) are not run. A failure names
  the file and the line of the block's opening fence, and the traceback points at the Markdown
  line that raised.
- No tracked file may cite a document outside the repository (the design notes or the shared
  folder the project was started from): the repository has to stand alone.

The examples run with one torch thread: on a shared 2-core machine, two threads wait on each
other whenever another job holds a core, which makes the per-step reward of an env rollout ~10x
slower (docs/benchmarks.md, "Threads"). The whole file takes well under a minute.
"""

from __future__ import annotations

import re
import subprocess
import traceback
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
PYTHON_LANGUAGES = {"python", "py", "python3"}
_FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})(?P<info>.*)$")


def python_blocks(text: str) -> list[tuple[int, str]]:
    """``(line, code)`` of every fenced Python block in Markdown ``text``, in order.

    ``line`` is the 1-based line of the opening fence. A block is Python when the first word of its
    info string is python/py/python3 (``{.python}`` style braces are accepted). The closing fence is
    the same character, at least as long, with nothing after it; an unclosed block runs to the end
    (CommonMark). Code indented under a list item loses the fence's indentation.
    """
    blocks = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        opening = _FENCE.match(lines[i])
        if opening is None or (opening["fence"][0] == "`" and "`" in opening["info"]):
            i += 1
            continue
        fence, indent = opening["fence"], len(opening["indent"].expandtabs())
        words = opening["info"].strip().strip("{}").lstrip(".").split()
        language = words[0].lower() if words else ""
        start = i
        body = []
        i += 1
        while i < len(lines):
            closing = _FENCE.match(lines[i])
            if (
                closing
                and closing["fence"][0] == fence[0]
                and len(closing["fence"]) >= len(fence)
                and not closing["info"].strip()
            ):
                break
            line = lines[i].expandtabs()
            body.append(line[min(indent, len(line) - len(line.lstrip(" "))) :])
            i += 1
        i += 1  # past the closing fence
        if language in PYTHON_LANGUAGES:
            blocks.append((start + 1, "\n".join(body) + "\n"))
    return blocks


def doc_files() -> list[Path]:
    """README.md and every Markdown file under docs/, as paths relative to the repository."""
    files = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    return [f.relative_to(ROOT) for f in files if f.is_file()]


DOCS_WITH_PYTHON = [f for f in doc_files() if python_blocks((ROOT / f).read_text(encoding="utf-8"))]


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.filterwarnings("ignore::UserWarning:glfw")  # dm_control's import without a display
@pytest.mark.parametrize("doc", DOCS_WITH_PYTHON, ids=str)
def test_python_blocks_run(doc, tmp_path, monkeypatch, one_thread):
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "__main__", "__file__": str(ROOT / doc)}
    for line, code in python_blocks((ROOT / doc).read_text(encoding="utf-8")):
        # Padded so that the traceback's line numbers are the Markdown file's.
        source = "\n" * line + code
        error = None
        try:
            exec(compile(source, str(doc), "exec"), namespace)
        except Exception as err:  # noqa: BLE001 - any error of the example is the failure
            # The traceback from the example's own frame on: File "docs/x.md", line N.
            error = "".join(traceback.format_exception(type(err), err, err.__traceback__.tb_next))
        if error is not None:
            pytest.fail(f"{doc}: the python block at line {line} raised:\n{error}", pytrace=False)


def test_there_are_python_blocks():
    # README's "Use the modules" at least; an empty list would make the test above vacuous.
    assert Path("README.md") in DOCS_WITH_PYTHON


def test_python_blocks_parser():
    text = "\n".join(
        [
            "# Title",
            "```python",  # 2
            "a = 1",
            "```",
            "```bash",
            "exit 1",
            "```",
            "- item",
            "  ```py",  # 9
            "  b = a + 1",
            "  ```",
            "````python",  # 12
            "```",
            "c = 3",
            "````",
            "~~~ {.python}",  # 16
            "d = 4",
            "~~~",
            "```",
            "not python",
            "```",
        ]
    )
    assert python_blocks(text) == [(2, "a = 1\n"), (9, "b = a + 1\n"), (12, "```\nc = 3\n"), (16, "d = 4\n")]


# -- the repository stands alone ------------------------------------------------------
# The design notes (by name, or as the bare word in capitals) and the shared folder beside the
# repository. Spelt in pieces so that this file matches neither itself nor a grep for them.
_NOTES = "DESIG" + "N"
_OUTSIDE = re.compile(rf"{_NOTES}\.md|\.\./shared|\b{_NOTES}\b")


def _repository_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
        return [Path(name) for name in out.decode().split("\0") if name]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout (e.g. an unpacked sdist)
        skip = {".git", ".venv", "build", "dist", "__pycache__", ".pytest_cache"}
        return [
            p.relative_to(ROOT)
            for p in ROOT.rglob("*")
            if p.is_file()
            and not skip & set(p.relative_to(ROOT).parts)
            and not any(part.endswith(".egg-info") for part in p.parts)
        ]


def test_no_file_refers_outside_the_repository():
    offending = []
    for name in _repository_files():
        path = ROOT / name
        if not path.is_file():  # deleted in the work tree, not yet in the index
            continue
        text = path.read_bytes().decode("utf-8", errors="ignore")
        for number, line in enumerate(text.splitlines(), 1):
            if _OUTSIDE.search(line):
                offending.append(f"{name}:{number}: {line.strip()[:120]}")
    assert not offending, (
        "these lines cite a document outside the repository; say what the reader needs here, "
        "or link a page under docs/:\n" + "\n".join(offending)
    )


LIBRARY_MODULES = sorted(
    ".".join(path.relative_to(ROOT).with_suffix("").parts)
    for path in (ROOT / "torchrl_annopref").rglob("*.py")
    if path.name != "__main__.py"
)


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("module", LIBRARY_MODULES)
def test_docstring_examples_run(module, one_thread):
    """Every ``Examples:`` block of the library runs as written (``doctest``; lines marked SKIP are not run)."""
    import doctest
    import importlib

    result = doctest.testmod(
        importlib.import_module(module), optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS
    )
    assert result.failed == 0, f"{result.failed} of {result.attempted} docstring examples of {module} failed"
