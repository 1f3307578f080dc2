# Local hooks only (no hook repositories are fetched): each runs the tool installed in the active environment
# (`pip install -e ".[test]"`), with pyproject.toml's settings, on the package, as .ci/run does.
#   pre-commit install     # then the hooks run on each commit
#   pre-commit run -a      # all of them, now
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
        files: ^fdtorchrl/
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check --force-exclude
        language: system
        types_or: [python, pyi]
        files: ^fdtorchrl/
      - id: basedpyright
        name: basedpyright
        entry: basedpyright fdtorchrl
        language: system
        types_or: [python, pyi]
        files: ^fdtorchrl/
        pass_filenames: false  # the whole package: a change in one module can break the types of another
