"""The documentation site (docs/conf.py, Sphinx): every public name has its reference page, and the site works.

- Every name in the ``__all__`` of the package and of each of its subpackages (and of the
  ``training`` and ``device`` modules) has an entry in docs/api/ (an ``autosummary`` line or a
  ``py:`` directive), and every entry names an object that exists: the reference cannot fall
  behind the code. The top-level names are listed in docs/api/index.rst, each linked to the entry of
  the same object.
- The SAC example's page highlights exactly the lines tagged ``# annopref``.
- Slow: the site builds with warnings as errors, its index page renders in headless Chromium and
  its search finds ``PreferenceFeedback`` (skips without chromium or playwright, like
  test_human_browser.py). ``ANNOPREF_DOCS_HTML`` names an already built site to use instead
  (.ci/run sets it after its own strict build).
"""

from __future__ import annotations

import contextlib
import functools
import http.server
import importlib
import os
import pkgutil
import re
import threading
from pathlib import Path

import pytest

import torchrl_annopref
from torchrl_annopref.human.testing import CHROMIUM, CHROMIUM_ARGS

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
API = DOCS / "api"
_DIRECTIVE = re.compile(r"^\.\. (?P<name>[\w:-]+)::\s*(?P<arg>.*)$")


def public_modules() -> list[str]:
    """The subpackages of torchrl_annopref, plus its public top-level modules that have an ``__all__``."""
    modules = []
    for info in pkgutil.iter_modules(torchrl_annopref.__path__):
        if info.name.startswith("_"):
            continue
        name = f"torchrl_annopref.{info.name}"
        if info.ispkg or hasattr(importlib.import_module(name), "__all__"):
            modules.append(name)
    return sorted(modules)


def reference_entries(text: str) -> set[str]:
    """The fully qualified names a docs/api page documents.

    An entry is a line of an ``autosummary`` block, or the argument of a ``py:data``/``py:class``/
    ``py:function`` directive, qualified by the ``currentmodule`` in force (a name that already
    starts with ``torchrl_annopref.`` is kept as it is).
    """
    entries, module, in_summary = set(), "", False
    for line in text.splitlines():
        directive = _DIRECTIVE.match(line)
        if directive:
            name, arg = directive["name"], directive["arg"].strip()
            in_summary = name == "autosummary"
            if name in ("currentmodule", "py:currentmodule", "automodule", "module", "py:module"):
                module = arg
            elif name in ("py:data", "py:class", "py:function", "autodata", "autoclass", "autofunction"):
                entries.add(_qualified(module, arg))
            continue
        if in_summary:
            stripped = line.strip()
            if not line.startswith("   ") and stripped:
                in_summary = False
            elif stripped and not stripped.startswith(":"):
                entries.add(_qualified(module, stripped))
    return entries


def _qualified(module: str, name: str) -> str:
    name = name.split("(")[0].strip()
    return name if name.startswith("torchrl_annopref.") or not module else f"{module}.{name}"


def _page(module: str) -> Path:
    return API / f"{module.rpartition('.')[2]}.rst"


def _resolve(qualified: str):
    """The object a dotted name names (``a.b.C`` -> module ``a.b``'s ``C``)."""
    parts = qualified.split(".")
    for split in range(len(parts) - 1, 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:split]))
        except ImportError:
            continue
        for attr in parts[split:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(qualified)


def test_reference_parser():
    text = "\n".join(
        [
            ".. currentmodule:: torchrl_annopref.reward",
            "",
            ".. autosummary::",
            "   :toctree: generated",
            "   :template: class.rst",
            "",
            "   RewardModelEnsemble",
            "   torchrl_annopref.data.PreferenceBuffer",
            "",
            "Prose that mentions Nothing.",
            "",
            ".. py:data:: DEVICE_TYPING",
            "",
            "   Text under it, not an entry.",
        ]
    )
    assert reference_entries(text) == {
        "torchrl_annopref.reward.RewardModelEnsemble",
        "torchrl_annopref.data.PreferenceBuffer",
        "torchrl_annopref.reward.DEVICE_TYPING",
    }


def test_every_subpackage_has_a_reference_page():
    modules = public_modules()
    assert {"torchrl_annopref.reward", "torchrl_annopref.hooks", "torchrl_annopref.human"} <= set(modules)
    missing = [m for m in modules if not _page(m).is_file()]
    assert not missing, f"no reference page for {missing}: add docs/api/<name>.rst and list it in docs/api/index.rst"
    toctree = (API / "index.rst").read_text(encoding="utf-8")
    unlisted = [m for m in modules if not re.search(rf"^   {m.rpartition('.')[2]}$", toctree, re.M)]
    assert not unlisted, f"docs/api/index.rst's toctree lacks {unlisted}"


@pytest.mark.parametrize("module", public_modules())
def test_every_public_name_has_a_reference_entry(module):
    entries = reference_entries(_page(module).read_text(encoding="utf-8"))
    names = importlib.import_module(module).__all__
    missing = sorted(n for n in names if f"{module}.{n}" not in entries)
    assert not missing, f"{_page(module).relative_to(ROOT)} has no entry for {missing} (in {module}.__all__)"
    for entry in entries:  # and no entry names something that is gone
        _resolve(entry)


def test_every_top_level_name_links_to_its_entry():
    index = (API / "index.rst").read_text(encoding="utf-8")
    documented = set().union(*(reference_entries(_page(m).read_text(encoding="utf-8")) for m in public_modules()))
    links = dict(re.findall(r"^   \* - ``(\w+)``\n     - :\w+:`([\w.]+)`", index, re.M))
    assert sorted(links) == sorted(torchrl_annopref.__all__)
    for name, target in links.items():
        assert target in documented, f"docs/api/index.rst links {name} to {target}, which has no entry"
        assert _resolve(target) is getattr(torchrl_annopref, name)


def test_the_sac_example_page_highlights_the_tagged_lines():
    page = (DOCS / "torchrl_integration.md").read_text(encoding="utf-8")
    block = re.search(r"```\{literalinclude\} \.\./(?P<path>\S+)\n(?P<options>(:.*\n)*)```", page)
    assert block, "docs/torchrl_integration.md has no literalinclude of the example"
    options = dict(re.findall(r"^:([\w-]+):[ \t]*(.*)$", block["options"], re.M))
    highlighted = set()
    for part in options["emphasize-lines"].split(","):
        first, _, last = part.partition("-")
        highlighted.update(range(int(first), int(last or first) + 1))
    lines = (ROOT / block["path"]).read_text(encoding="utf-8").splitlines()
    tagged = {i for i, line in enumerate(lines, 1) if "  # annopref" in line}
    assert len(tagged) == 13
    assert highlighted == tagged, f"emphasize-lines should be {sorted(tagged)}"


# -- the built site -------------------------------------------------------------------------------


def _need_browser():
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError as err:
        pytest.skip(f"Python playwright is not installed ({err}); run scripts/install_browser_test_deps.sh")
    if not (os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        pytest.skip(f"no chromium at {CHROMIUM}; run scripts/install_browser_test_deps.sh")


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The built site: ``ANNOPREF_DOCS_HTML`` if set, else a strict build (warnings are errors) of docs/."""
    if os.environ.get("ANNOPREF_DOCS_HTML"):
        return Path(os.environ["ANNOPREF_DOCS_HTML"])
    sphinx = pytest.importorskip("sphinx.cmd.build", reason="sphinx is not installed (the docs extra)")
    out = tmp_path_factory.mktemp("html")
    status = sphinx.build_main(
        ["-W", "--keep-going", "-q", "-b", "html", "-d", str(out / ".doctrees"), str(DOCS), str(out)]
    )
    assert status == 0, "the site did not build without warnings (run `make -C docs html`)"
    return out


@contextlib.contextmanager
def served(folder: Path):
    handler = functools.partial(_QuietHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@pytest.mark.slow
def test_the_site_renders_and_its_search_finds_preference_feedback(site):
    _need_browser()
    from playwright.sync_api import expect, sync_playwright

    with served(site) as base, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            errors = []
            page.on("pageerror", lambda err: errors.append(str(err)))
            page.goto(base + "index.html")
            expect(page.locator("h1")).to_contain_text("torchrl-annopref documentation")
            expect(page.locator(".sidebar-tree")).to_contain_text("API reference")
            expect(page.locator(".sidebar-tree")).to_contain_text("Annotated PEBBLE in your own TorchRL loop")
            # The search box of the index page, as a reader uses it.
            page.fill("input[name=q]", "PreferenceFeedback")
            page.press("input[name=q]", "Enter")
            page.wait_for_url("**/search.html?q=PreferenceFeedback*")
            hit = page.locator("#search-results a[href*='torchrl_annopref.hooks.PreferenceFeedback']").first
            expect(hit).to_be_visible(timeout=20_000)
            hit.click()
            expect(page.locator("dl.py.class > dt").first).to_contain_text("PreferenceFeedback")
            expect(page.locator("article")).to_contain_text("Examples")
            assert not errors, errors
        finally:
            browser.close()
