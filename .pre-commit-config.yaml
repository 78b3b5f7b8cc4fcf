# The checks of .ci/run, before each commit: `pre-commit install` once, in the project's venv
# (pip install -e ".[lint]"). Every hook is local and runs a tool from that venv, so nothing is
# fetched: run git commit (or `pre-commit run --all-files`) with the venv active.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format
        entry: ruff format --force-exclude
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy (the files of [tool.mypy] in pyproject.toml)
        entry: mypy
        language: system
        types_or: [python, pyi]
        pass_filenames: false
      # From the pre-commit-hooks package (in the lint extra), run as local commands.
      - id: trailing-whitespace
        name: trailing whitespace
        entry: trailing-whitespace-fixer
        language: system
        types: [text]
        # The SAC example's diff has context lines that are a single space.
        exclude: ^docs/torchrl_integration\.md$
      - id: end-of-file-fixer
        name: end of file
        entry: end-of-file-fixer
        language: system
        types: [text]
        exclude: ^docs/results/  # written by the benchmark scripts as they are
      - id: check-yaml
        name: check yaml
        entry: check-yaml
        language: system
        types: [yaml]
      - id: check-toml
        name: check toml
        entry: check-toml
        language: system
        types: [toml]
      - id: check-merge-conflict
        name: check merge conflict markers
        entry: check-merge-conflict
        language: system
        types: [text]
      - id: check-added-large-files
        name: check added large files
        entry: check-added-large-files --maxkb=2048
        language: system
