# `pip install pre-commit && pre-commit install --hook-type pre-commit --hook-type commit-msg`:
# the checks .ci/run makes, before each commit, with the venv's pinned tools (pyproject.toml's test extra)
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy (pyproject.toml's [tool.mypy])
        entry: mypy
        language: system
        pass_filenames: false
        types: [python]
      - id: subject-length
        name: commit subject of at most 72 characters, detail in the body
        entry: python .ci/check_subject.py
        language: system
        stages: [commit-msg]
