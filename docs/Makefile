# The documentation site: `make -C docs html`, then open docs/_build/html/index.html.
# Warnings are errors (a broken reference, an undocumented public name, a page outside the toctree).
SPHINXBUILD ?= sphinx-build
SPHINXOPTS ?= -W --keep-going

.PHONY: html clean
html:
	rm -rf api/generated  # autosummary remakes it; a page of a removed name would be left over
	$(SPHINXBUILD) $(SPHINXOPTS) -b html . _build/html

clean:
	rm -rf _build api/generated
