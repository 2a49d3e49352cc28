# The checks .ci/run makes besides the tests, before every commit: `pre-commit install` once,
# or `pre-commit run --all-files` by hand. Local hooks: they use the project's virtual
# environment (ruff and mypy come with the `dev` extra), so no hook is downloaded.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check
        language: system
        types: [python]
      - id: mypy
        name: mypy
        entry: mypy
        language: system
        pass_filenames: false
        types: [python]
