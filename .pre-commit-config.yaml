# pre-commit install   # then every commit runs the same linters as .ci/run
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff
      - id: ruff-format
  - repo: local
    hooks:
      - id: import-graph
        name: no import cycle, no import from a higher layer
        entry: python tools/import_graph.py --check
        language: system
        pass_filenames: false
        types: [python]
