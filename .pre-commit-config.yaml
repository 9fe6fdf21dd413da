# pre-commit install   (then ruff runs on every commit; `pre-commit run --all-files` checks the tree)
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: python -m ruff check --force-exclude
        language: system
        types: [python]
      - id: ruff-format-check
        name: ruff format (check only)
        entry: python -m ruff format --check --force-exclude
        language: system
        types: [python]
        stages: [manual]
