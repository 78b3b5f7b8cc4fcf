"""The build's one rule pyproject.toml cannot state: the checkout's packages stay out of the wheel.

``recipes`` and ``benchmarks`` are in pyproject.toml's package list so that the editable install exposes them
(``import recipes.analyze`` from benchmarks/ and tests/); a regular wheel ships ``torchrl_annopref`` alone, so
that installing the library adds no top-level ``recipes`` or ``benchmarks`` package to an environment.
"""

from setuptools import setup
from setuptools.command.build_py import build_py

CHECKOUT_ONLY = ("recipes", "benchmarks")


class LibraryOnlyBuildPy(build_py):
    """``build_py`` without :data:`CHECKOUT_ONLY` unless it builds an editable install."""

    def finalize_options(self) -> None:
        super().finalize_options()
        if not self.editable_mode:
            self.packages = [p for p in self.packages if p.split(".")[0] not in CHECKOUT_ONLY]


setup(cmdclass={"build_py": LibraryOnlyBuildPy})
