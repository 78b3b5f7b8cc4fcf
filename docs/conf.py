"""Sphinx configuration of the documentation site: the Markdown pages of docs/ and an API reference.

Build it with ``make -C docs html`` (or ``sphinx-build -W --keep-going -b html docs docs/_build/html``).
The build uses no network: there is no intersphinx, so references to torch, tensordict, torchrl and
numpy objects cannot be resolved and are ignored by name (``nitpick_ignore_regex`` below); every other
unresolved reference, and every public name without a docstring, is a warning, and CI builds with
warnings as errors.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the package of this checkout, not an installed one

import torchrl_annopref  # noqa: E402 - after the path above

project = "torchrl-annopref"
author = "the torchrl-annopref authors"
copyright = "the torchrl-annopref authors"
release = torchrl_annopref.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
templates_path = ["_templates"]
exclude_patterns = ["_build", "_templates", "_scripts"]

# -- strictness ----------------------------------------------------------------------------------
nitpicky = True
# No intersphinx (no network at build time): names of these third-party packages, which appear in
# signatures and type hints, have nowhere to link to. Only those packages are ignored; a broken
# reference to this project's own names still fails the build.
nitpick_ignore_regex = [
    ("py:.*", r"(torch|tensordict|torchrl|numpy|np|nn|captum|fastapi|starlette|pydantic|uvicorn|PIL|logging)(\..*)?"),
    # Abbreviated forms napoleon and autodoc leave in type hints of those packages' objects.
    (
        "py:class",
        r"(Tensor|TensorDict|TensorDictBase|NestedKey|Module|Generator|Transform|ReplayBuffer|LossModule|"
        r"TensorSpec|Composite|EnvBase|Trainer|Storage|ndarray|Path|TestClient|FastAPI|BaseModel|"
        r"DeviceLikeType|optional)",
    ),
    # Standard-library objects: intersphinx would link them to the Python docs.
    ("py:.*", r"(pathlib|os|collections\.abc|typing|threading|sqlite3|re|datetime|enum)\..*"),
    # Methods the project's modules inherit from torch.nn.Module and torchrl's LossModule, which
    # document them; the docstrings name them unqualified (:meth:`state_dict`).
    ("py:(meth|func)", r"(.*\.)?(state_dict|load_state_dict|set_extra_state|get_extra_state|set_keys)"),
    # TorchRL's LossModule convention: ``default_keys = _AcceptedKeys``, a private dataclass of key names
    # (documented by AnnotatedPreferenceLoss's own "keys" argument and its set_keys).
    ("py:class", r"torchrl_annopref\..*\._AcceptedKeys"),
    # to_device's TypeVar (a Tensor or a TensorDictBase): a type parameter, not an object with a page.
    ("py:class", r"torchrl_annopref\.device\.T"),
]

# -- MyST: the Markdown pages --------------------------------------------------------------------
myst_enable_extensions = ["dollarmath", "colon_fence", "deflist"]
myst_heading_anchors = 4  # the pages link to each other's sections by GitHub-style anchors

# -- autodoc / autosummary / napoleon ------------------------------------------------------------
autosummary_generate = True
autosummary_imported_members = True
autodoc_default_options = {"members": True, "show-inheritance": True, "member-order": "bysource"}
autodoc_typehints = "signature"
autodoc_preserve_defaults = True
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
# Napoleon writes the Args sections as its own lists: the docstrings name several arguments in one
# entry ("observation_key, action_key: ...") and give types in prose ("int or sequence of int").
napoleon_use_param = False
napoleon_use_keyword = False

# -- HTML ----------------------------------------------------------------------------------------
html_theme = "furo"
html_title = f"torchrl-annopref {release}"
html_static_path: list[str] = []
html_show_sourcelink = False


# The modules whose ``__all__`` is the public API, one reference page each (docs/api/<name>.rst).
API_MODULES = [
    "torchrl_annopref.reward",
    "torchrl_annopref.data",
    "torchrl_annopref.objectives",
    "torchrl_annopref.saliency",
    "torchrl_annopref.teachers",
    "torchrl_annopref.queries",
    "torchrl_annopref.hooks",
    "torchrl_annopref.training",
    "torchrl_annopref.human",
    "torchrl_annopref.evaluation",
    "torchrl_annopref.device",
]


def _constant_docstring(what, name, obj, lines):
    """A constant's docstring: its ``#:`` comment where it is assigned, and the names it holds.

    A constant documented under its subpackage (``torchrl_annopref.teachers.PRESETS``) is assigned
    in a submodule, where autodoc does not look for the comment; without it autodoc would show the
    docstring of ``dict`` or ``tuple``.
    """
    if what != "data" or not isinstance(obj, (tuple, list, dict)):
        return
    from sphinx.pycode import ModuleAnalyzer

    module, _, short = name.rpartition(".")
    package = importlib.import_module(module)
    comment: list[str] = []
    for submodule in [package.__name__, *sorted(m for m in sys.modules if m.startswith(package.__name__ + "."))]:
        try:
            docs = ModuleAnalyzer.for_module(submodule).find_attr_docs()
        except Exception:  # noqa: BLE001 - a module without source (compiled, or imported lazily)
            continue
        if ("", short) in docs:
            comment = [line for line in docs[("", short)] if line]
            break
    held = ", ".join(f"``{k!r}``" for k in obj)
    lines[:] = [*comment, "", f"{'Keys' if isinstance(obj, dict) else 'Values'}: {held}."]


def _resolve_project_alias(app, env, node, contnode):
    """Resolves a reference to a project name by the path it is imported from.

    The docstrings name objects as users import them (``torchrl_annopref.PreferenceKeys``,
    ``RewardModelEnsemble.concat_inputs``); the reference documents each in its subpackage
    (``torchrl_annopref.data.PreferenceKeys``). A reference resolves when exactly one documented
    project object has that dotted name as its tail; otherwise the warning stands.
    """
    if node.get("refdomain") != "py":
        return None
    target = node["reftarget"].lstrip(".~")
    tail = target.removeprefix("torchrl_annopref.")
    domain = env.get_domain("py")
    matches = [
        name
        for name, entry in domain.objects.items()
        if not entry.aliased and name.startswith("torchrl_annopref.") and (name == target or name.endswith("." + tail))
    ]
    if len(matches) != 1:
        return None
    node["reftarget"] = matches[0]
    return domain.resolve_xref(env, node["refdoc"], app.builder, node["reftype"], matches[0], node, contnode)


def _warn_on_missing_docstring(app, what, name, obj, options, lines):
    """A public name (one in an ``__all__``) documented without a docstring is a warning."""
    if lines or what in ("module", "attribute", "method", "property"):
        return
    module, _, short = name.rpartition(".")
    if module in API_MODULES and short in importlib.import_module(module).__all__:
        from sphinx.util import logging

        logging.getLogger(__name__).warning(f"{name} is public (in {module}.__all__) but has no docstring")


def _process_docstring(app, what, name, obj, options, lines):
    _constant_docstring(what, name, obj, lines)
    _warn_on_missing_docstring(app, what, name, obj, options, lines)


def setup(app):
    app.connect("missing-reference", _resolve_project_alias)
    app.connect("autodoc-process-docstring", _process_docstring)
